//! Initialising ResFlowNet's encoder from ImageNet weights in torchvision's `resnet50`
//! naming, as the paper does (everything but the 12-channel first conv).
//!
//! torchvision's names map to ours as
//! `bn1.*` → `conv1.1.*`, `conv1.weight` → `conv1.0.weight`,
//! `layerS.i.convK.weight` → `layerS.i.cK.0.weight`, `layerS.i.bnK.*` → `layerS.i.cK.1.*`,
//! `layerS.i.downsample.{0,1}.*` → `layerS.i.proj.{0,1}.*`; `fc.*` has no counterpart.
//! A mapped tensor loads only if its shape matches ours, so `conv1.weight` (3 input channels
//! in torchvision, 12 here) is skipped and keeps its fresh initialisation.
//!
//! The GeoNet layout differs from torchvision's in two ways, which this loader reports
//! rather than hides: the stride-2 block is the **last** of each stage instead of the first
//! (weight shapes are the same, so those weights load, but they run at a different
//! resolution than in ImageNet training), and every block has a projection shortcut while
//! torchvision has one only in block 0 — the other projections stay freshly initialised and
//! are listed in [`TorchvisionReport::not_loaded`], with the whole decoder.

use std::path::Path;

use super::ResFlowNet;
use crate::nn::Module;
use crate::nn::checkpoint::{
    CheckpointError, StateDict, load_matching, read_safetensors, state_dict,
};
use crate::tensor::Element;

/// What [`load_torchvision_resnet50`] did.
#[derive(Clone, Debug, Default)]
pub struct TorchvisionReport {
    /// `(torchvision name, our name)` of every tensor loaded.
    pub loaded: Vec<(String, String)>,
    /// `(torchvision name, reason)` of every tensor in the file that was not loaded.
    pub skipped: Vec<(String, String)>,
    /// Our parameters and buffers that the file did not initialise (the first conv, the extra
    /// projections, the decoder and flow heads).
    pub not_loaded: Vec<String>,
}

/// Our name for a torchvision `resnet50` state-dict name, if it has one.
pub fn torchvision_to_resflownet(name: &str) -> Option<String> {
    if let Some(rest) = name.strip_prefix("bn1.") {
        return Some(format!("conv1.1.{rest}"));
    }
    if name == "conv1.weight" {
        return Some("conv1.0.weight".into());
    }
    let mut parts = name.splitn(3, '.');
    let (layer, block, rest) = (parts.next()?, parts.next()?, parts.next()?);
    if !(layer.starts_with("layer") && block.chars().all(|c| c.is_ascii_digit())) {
        return None;
    }
    let (module, field) = rest.split_once('.')?;
    let mapped = match module {
        "conv1" | "conv2" | "conv3" => format!("c{}.0.{field}", &module[4..]),
        "bn1" | "bn2" | "bn3" => format!("c{}.1.{field}", &module[2..]),
        "downsample" => format!("proj.{field}"),
        _ => return None,
    };
    Some(format!("{layer}.{block}.{mapped}"))
}

/// Loads the encoder of `net` from a safetensors file with torchvision `resnet50` names
/// (F32/F64 weights, I64 `num_batches_tracked`), mapping names as in the module docs and
/// loading only tensors whose shape matches. Returns what was loaded, skipped and left alone.
pub fn load_torchvision_resnet50<T: Element>(
    net: &mut ResFlowNet<T>,
    path: impl AsRef<Path>,
) -> Result<TorchvisionReport, CheckpointError> {
    let (file, _) = read_safetensors::<T>(path.as_ref())?;
    Ok(load_torchvision_state(net, file))
}

/// [`load_torchvision_resnet50`] from an in-memory state dict with torchvision names.
pub fn load_torchvision_state<T: Element>(
    net: &mut ResFlowNet<T>,
    file: StateDict<T>,
) -> TorchvisionReport {
    let ours = state_dict(net);
    let mut mapped: StateDict<T> = StateDict::new();
    let mut report = TorchvisionReport::default();
    let mut back = std::collections::BTreeMap::new();
    for (tv, entry) in file {
        match torchvision_to_resflownet(&tv) {
            None => report
                .skipped
                .push((tv, "no counterpart in ResFlowNet".into())),
            Some(n) => match ours.get(&n) {
                None => report
                    .skipped
                    .push((tv, format!("ResFlowNet has no `{n}` in this configuration"))),
                Some(o) if o.shape() != entry.shape() => report.skipped.push((
                    tv,
                    format!(
                        "shape {:?} differs from `{n}` {:?}",
                        entry.shape(),
                        o.shape()
                    ),
                )),
                Some(_) => {
                    back.insert(n.clone(), tv);
                    mapped.insert(n, entry);
                }
            },
        }
    }
    let (loaded, _) = load_matching(net as &mut dyn Module<T>, &mapped);
    for n in &loaded {
        report.loaded.push((back[n].clone(), n.clone()));
    }
    let loaded: std::collections::HashSet<&String> = loaded.iter().collect();
    report.not_loaded = ours
        .keys()
        .filter(|k| !loaded.contains(k))
        .cloned()
        .collect();
    report
}

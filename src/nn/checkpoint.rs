//! Checkpoints in safetensors: a module's parameters and buffers by name, optionally with an
//! optimiser's state, written atomically (temporary file + rename) and read back with typed
//! errors that name the offending tensor and file.
//!
//! File layout: one tensor per name. Parameters and float buffers are stored in the module's
//! element type (`F32` for `f32` models); integer counters (`num_batches_tracked`) as `I64`
//! scalars, as PyTorch does, so a PyTorch `state_dict()` saved with `safetensors.torch` loads
//! by name and vice versa. Optimiser state lives under its own namespace (`adam.`, `sgd.`),
//! which model loading ignores. Metadata is a single key, `resflow`, holding a JSON object
//! with sorted keys (one key keeps the file bytes deterministic).

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::module::{Module, Visitor};
use crate::tensor::{Element, Tensor};

/// Name prefixes reserved for optimiser state; [`load_module`] skips them.
pub const OPTIMIZER_NAMESPACES: &[&str] = &["adam.", "sgd."];

/// The metadata key under which the JSON metadata object is stored.
pub const METADATA_KEY: &str = "resflow";

/// One entry of a state dict: a float tensor, or an integer scalar.
#[derive(Clone, Debug)]
pub enum StateEntry<T: Element> {
    /// A float tensor (parameter, float buffer, optimiser moment).
    Float(Tensor<T>),
    /// An integer scalar (`num_batches_tracked`, an optimiser step count).
    Int(i64),
}

impl<T: Element> StateEntry<T> {
    /// The entry's shape (`[]` for an integer scalar).
    pub fn shape(&self) -> Vec<usize> {
        match self {
            StateEntry::Float(t) => t.shape().to_vec(),
            StateEntry::Int(_) => vec![],
        }
    }
}

/// Named state, sorted by name.
pub type StateDict<T> = BTreeMap<String, StateEntry<T>>;

/// What can go wrong reading or writing a checkpoint. Every variant names the file, and the
/// tensor where there is one.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be read or written.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid safetensors (or could not be serialised).
    #[error("checkpoint {path}: invalid safetensors: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// The module has a tensor the file lacks.
    #[error("checkpoint {path}: missing tensor `{name}`")]
    Missing {
        /// The tensor's name.
        name: String,
        /// The file.
        path: PathBuf,
    },
    /// The file has a tensor the module lacks.
    #[error(
        "checkpoint {path}: unexpected tensor `{name}` (the module has no such parameter or buffer)"
    )]
    Unexpected {
        /// The tensor's name.
        name: String,
        /// The file.
        path: PathBuf,
    },
    /// A tensor's shape differs from the module's.
    #[error(
        "checkpoint {path}: tensor `{name}` has shape {found:?}, the module expects {expected:?}"
    )]
    Shape {
        /// The tensor's name.
        name: String,
        /// The file.
        path: PathBuf,
        /// The module's shape.
        expected: Vec<usize>,
        /// The file's shape.
        found: Vec<usize>,
    },
    /// A tensor's dtype cannot be used for this entry.
    #[error("checkpoint {path}: tensor `{name}` has dtype {found}, expected {expected}")]
    Dtype {
        /// The tensor's name.
        name: String,
        /// The file.
        path: PathBuf,
        /// What was wanted.
        expected: String,
        /// What the file has.
        found: String,
    },
}

fn io_err(path: &Path, source: std::io::Error) -> CheckpointError {
    CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Everything `module` owns, by name: parameters and float buffers as [`StateEntry::Float`]
/// (detached copies sharing storage), counters as [`StateEntry::Int`].
pub fn state_dict<T: Element>(module: &mut dyn Module<T>) -> StateDict<T> {
    struct S<T: Element>(StateDict<T>);
    impl<T: Element> Visitor<T> for S<T> {
        fn param(&mut self, name: &str, t: &mut Tensor<T>) {
            self.0
                .insert(name.to_string(), StateEntry::Float(t.detach()));
        }
        fn buffer(&mut self, name: &str, t: &mut Tensor<T>) {
            self.0
                .insert(name.to_string(), StateEntry::Float(t.detach()));
        }
        fn counter(&mut self, name: &str, c: &mut i64) {
            self.0.insert(name.to_string(), StateEntry::Int(*c));
        }
    }
    let mut s = S(BTreeMap::new());
    module.visit("", &mut s);
    s.0
}

/// The expected entries of a module: name → (shape, is_counter).
fn expected_entries<T: Element>(module: &mut dyn Module<T>) -> Vec<(String, Vec<usize>, bool)> {
    struct E(Vec<(String, Vec<usize>, bool)>);
    impl<T: Element> Visitor<T> for E {
        fn param(&mut self, name: &str, t: &mut Tensor<T>) {
            self.0.push((name.to_string(), t.shape().to_vec(), false));
        }
        fn buffer(&mut self, name: &str, t: &mut Tensor<T>) {
            self.0.push((name.to_string(), t.shape().to_vec(), false));
        }
        fn counter(&mut self, name: &str, _c: &mut i64) {
            self.0.push((name.to_string(), vec![], true));
        }
    }
    let mut e = E(Vec::new());
    module.visit("", &mut e);
    e.0
}

/// Whether `name` lies in an optimiser namespace.
pub fn is_optimizer_entry(name: &str) -> bool {
    OPTIMIZER_NAMESPACES.iter().any(|p| name.starts_with(p))
}

/// Copies `state` into `module` by name. Checks everything first and changes nothing on
/// error: every parameter and float buffer must be present with the module's shape; a missing
/// counter (`num_batches_tracked`, absent from old PyTorch files) keeps its value; with
/// `strict`, an entry the module lacks (outside the optimiser namespaces) is an error.
/// `path` only labels errors. Parameters keep their autodiff identity (values are assigned).
pub fn load_state_dict<T: Element>(
    module: &mut dyn Module<T>,
    state: &StateDict<T>,
    strict: bool,
    path: &Path,
) -> Result<(), CheckpointError> {
    let expected = expected_entries(module);
    for (name, shape, is_counter) in &expected {
        match (state.get(name), is_counter) {
            (None, true) => {}
            (None, false) => {
                return Err(CheckpointError::Missing {
                    name: name.clone(),
                    path: path.to_path_buf(),
                });
            }
            (Some(StateEntry::Int(_)), true) => {}
            (Some(StateEntry::Float(t)), false) => {
                if t.shape() != &shape[..] {
                    return Err(CheckpointError::Shape {
                        name: name.clone(),
                        path: path.to_path_buf(),
                        expected: shape.clone(),
                        found: t.shape().to_vec(),
                    });
                }
            }
            (Some(StateEntry::Float(_)), true) => {
                return Err(CheckpointError::Dtype {
                    name: name.clone(),
                    path: path.to_path_buf(),
                    expected: "an integer scalar".into(),
                    found: "a float tensor".into(),
                });
            }
            (Some(StateEntry::Int(_)), false) => {
                return Err(CheckpointError::Dtype {
                    name: name.clone(),
                    path: path.to_path_buf(),
                    expected: format!("a float tensor of shape {shape:?}"),
                    found: "an integer".into(),
                });
            }
        }
    }
    if strict {
        let known: std::collections::HashSet<&str> =
            expected.iter().map(|(n, _, _)| n.as_str()).collect();
        if let Some(extra) = state
            .keys()
            .find(|k| !known.contains(k.as_str()) && !is_optimizer_entry(k))
        {
            return Err(CheckpointError::Unexpected {
                name: extra.clone(),
                path: path.to_path_buf(),
            });
        }
    }
    struct L<'a, T: Element>(&'a StateDict<T>);
    impl<T: Element> Visitor<T> for L<'_, T> {
        fn param(&mut self, name: &str, t: &mut Tensor<T>) {
            if let Some(StateEntry::Float(s)) = self.0.get(name) {
                t.assign_values(s.data());
            }
        }
        fn buffer(&mut self, name: &str, t: &mut Tensor<T>) {
            self.param(name, t)
        }
        fn counter(&mut self, name: &str, c: &mut i64) {
            if let Some(StateEntry::Int(v)) = self.0.get(name) {
                *c = *v;
            }
        }
    }
    module.visit("", &mut L(state));
    Ok(())
}

fn dtype_name(d: Dtype) -> String {
    format!("{d:?}")
}

fn view_to_entry<T: Element>(
    name: &str,
    view: &TensorView<'_>,
    path: &Path,
) -> Result<StateEntry<T>, CheckpointError> {
    let bytes = view.data();
    let shape = view.shape().to_vec();
    match view.dtype() {
        Dtype::F32 => {
            let v: Vec<T> = bytes
                .chunks_exact(4)
                .map(|c| T::of(f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64))
                .collect();
            Ok(StateEntry::Float(Tensor::from_vec(v, &shape)))
        }
        Dtype::F64 => {
            let v: Vec<T> = bytes
                .chunks_exact(8)
                .map(|c| T::of(f64::from_le_bytes(c.try_into().expect("8 bytes"))))
                .collect();
            Ok(StateEntry::Float(Tensor::from_vec(v, &shape)))
        }
        Dtype::I64 if shape.iter().product::<usize>() == 1 => Ok(StateEntry::Int(
            i64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")),
        )),
        d => Err(CheckpointError::Dtype {
            name: name.to_string(),
            path: path.to_path_buf(),
            expected: "F32, F64, or an I64 scalar".into(),
            found: dtype_name(d),
        }),
    }
}

/// Reads a safetensors file into a state dict (F32/F64 tensors converted to `T`, I64 scalars
/// as integers) and its `resflow` metadata object (empty if absent).
pub fn read_safetensors<T: Element>(
    path: impl AsRef<Path>,
) -> Result<(StateDict<T>, BTreeMap<String, String>), CheckpointError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    let fmt = |e: safetensors::SafeTensorError| CheckpointError::Format {
        path: path.to_path_buf(),
        message: format!("{e:?}"),
    };
    let st = SafeTensors::deserialize(&bytes).map_err(fmt)?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let e = view_to_entry::<T>(&name, &view, path)?;
        out.insert(name, e);
    }
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(fmt)?;
    let mut m = BTreeMap::new();
    if let Some(h) = meta.metadata()
        && let Some(js) = h.get(METADATA_KEY)
        && let Ok(obj) = serde_json::from_str::<BTreeMap<String, String>>(js)
    {
        m = obj;
    }
    Ok((out, m))
}

/// An entry as safetensors stores it: dtype, shape, little-endian bytes.
type RawEntry = (Dtype, Vec<usize>, Vec<u8>);

/// Raw little-endian bytes of one entry.
fn entry_bytes<T: Element>(e: &StateEntry<T>) -> RawEntry {
    match e {
        StateEntry::Int(v) => (Dtype::I64, vec![], v.to_le_bytes().to_vec()),
        StateEntry::Float(t) => {
            if T::NAME == "f64" {
                let b = t
                    .data()
                    .iter()
                    .flat_map(|v| v.as_f64().to_le_bytes())
                    .collect();
                (Dtype::F64, t.shape().to_vec(), b)
            } else {
                let b = t
                    .data()
                    .iter()
                    .flat_map(|v| (v.as_f64() as f32).to_le_bytes())
                    .collect();
                (Dtype::F32, t.shape().to_vec(), b)
            }
        }
    }
}

/// Writes `state` (and `metadata`, stored as one JSON object) to `path` atomically: the bytes
/// go to a temporary file in the same directory, which is flushed to disk and then renamed
/// over `path`, so a crash leaves either the old file or the new one.
pub fn write_safetensors<T: Element>(
    path: impl AsRef<Path>,
    state: &StateDict<T>,
    metadata: &BTreeMap<String, String>,
) -> Result<(), CheckpointError> {
    let path = path.as_ref();
    let raw: Vec<(String, RawEntry)> = state
        .iter()
        .map(|(n, e)| (n.clone(), entry_bytes(e)))
        .collect();
    let fmt = |e: safetensors::SafeTensorError| CheckpointError::Format {
        path: path.to_path_buf(),
        message: format!("{e:?}"),
    };
    let mut views = Vec::with_capacity(raw.len());
    for (n, (d, s, b)) in &raw {
        views.push((n.as_str(), TensorView::new(*d, s.clone(), b).map_err(fmt)?));
    }
    let meta: Option<HashMap<String, String>> = Some(HashMap::from([(
        METADATA_KEY.to_string(),
        serde_json::to_string(metadata).expect("metadata serialises"),
    )]));
    let bytes = safetensors::serialize(views, &meta).map_err(fmt)?;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let file_name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".into());
    let tmp = dir.join(format!(".{file_name}.tmp.{}", std::process::id()));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io_err(path, e)
    })
}

/// Saves `module`'s parameters and buffers to `path` (atomic; see [`write_safetensors`]).
pub fn save_module<T: Element>(
    module: &mut dyn Module<T>,
    path: impl AsRef<Path>,
) -> Result<(), CheckpointError> {
    write_safetensors(path, &state_dict(module), &BTreeMap::new())
}

/// Loads `module`'s parameters and buffers from `path`, strictly: a missing, extra
/// (outside the optimiser namespaces) or mis-shaped tensor is an error naming it, and the
/// module is left unchanged.
pub fn load_module<T: Element>(
    module: &mut dyn Module<T>,
    path: impl AsRef<Path>,
) -> Result<(), CheckpointError> {
    let path = path.as_ref();
    let (state, _) = read_safetensors::<T>(path)?;
    load_state_dict(module, &state, true, path)
}

/// Loads into `module` the entries of `path` named `prefix` + a name of `module` (e.g. the
/// `stereo.` network of a whole-system file), strictly for the module: each of its tensors
/// must be there with its shape. Entries outside `prefix` are ignored.
pub fn load_module_prefixed<T: Element>(
    module: &mut dyn Module<T>,
    path: impl AsRef<Path>,
    prefix: &str,
) -> Result<(), CheckpointError> {
    let path = path.as_ref();
    let (state, _) = read_safetensors::<T>(path)?;
    let inner: StateDict<T> = state
        .into_iter()
        .filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v)))
        .collect();
    load_state_dict(module, &inner, true, path)
}

/// State an optimiser keeps between steps, saved in the checkpoint beside the model.
pub trait OptimizerState<T: Element> {
    /// Entries to save, each name inside the optimiser's namespace (e.g. `adam.m.<param>`).
    fn state_entries(&self) -> StateDict<T>;
    /// Restores from the entries of a checkpoint (it ignores names outside its namespace);
    /// `path` labels errors.
    fn load_state_entries(
        &mut self,
        state: &StateDict<T>,
        path: &Path,
    ) -> Result<(), CheckpointError>;
}

/// Saves `module` and, if given, the optimiser's state to one file, with `metadata`
/// (training epoch, config, ...) as a JSON object. Atomic.
pub fn save_checkpoint<T: Element>(
    path: impl AsRef<Path>,
    module: &mut dyn Module<T>,
    optimizer: Option<&dyn OptimizerState<T>>,
    metadata: &BTreeMap<String, String>,
) -> Result<(), CheckpointError> {
    let mut state = state_dict(module);
    if let Some(o) = optimizer {
        state.extend(o.state_entries());
    }
    write_safetensors(path, &state, metadata)
}

/// Loads a file written by [`save_checkpoint`]: the module strictly (as [`load_module`]),
/// then the optimiser's state if one is given. Returns the metadata.
pub fn load_checkpoint<T: Element>(
    path: impl AsRef<Path>,
    module: &mut dyn Module<T>,
    optimizer: Option<&mut dyn OptimizerState<T>>,
) -> Result<BTreeMap<String, String>, CheckpointError> {
    let path = path.as_ref();
    let (state, meta) = read_safetensors::<T>(path)?;
    load_state_dict(module, &state, true, path)?;
    if let Some(o) = optimizer {
        o.load_state_entries(&state, path)?;
    }
    Ok(meta)
}

/// A tensor that [`load_matching`] did not load: `(name, module's shape, file's shape)`.
pub type ShapeMismatch = (String, Vec<usize>, Vec<usize>);

/// Copies into `module` every entry of `state` whose name it has and whose shape matches,
/// leaving everything else as it is (a lenient load, for partial initialisation). Returns the
/// names that were loaded and the `(name, expected, found)` shape mismatches that were not.
pub fn load_matching<T: Element>(
    module: &mut dyn Module<T>,
    state: &StateDict<T>,
) -> (Vec<String>, Vec<ShapeMismatch>) {
    struct M<'a, T: Element> {
        state: &'a StateDict<T>,
        loaded: Vec<String>,
        mismatched: Vec<ShapeMismatch>,
    }
    impl<T: Element> M<'_, T> {
        fn float(&mut self, name: &str, t: &mut Tensor<T>) {
            match self.state.get(name) {
                Some(StateEntry::Float(s)) if s.shape() == t.shape() => {
                    t.assign_values(s.data());
                    self.loaded.push(name.to_string());
                }
                Some(e) => self
                    .mismatched
                    .push((name.to_string(), t.shape().to_vec(), e.shape())),
                None => {}
            }
        }
    }
    impl<T: Element> Visitor<T> for M<'_, T> {
        fn param(&mut self, name: &str, t: &mut Tensor<T>) {
            self.float(name, t)
        }
        fn buffer(&mut self, name: &str, t: &mut Tensor<T>) {
            self.float(name, t)
        }
        fn counter(&mut self, name: &str, c: &mut i64) {
            if let Some(StateEntry::Int(v)) = self.state.get(name) {
                *c = *v;
                self.loaded.push(name.to_string());
            }
        }
    }
    let mut m = M {
        state,
        loaded: Vec::new(),
        mismatched: Vec::new(),
    };
    module.visit("", &mut m);
    (m.loaded, m.mismatched)
}

//! Builds a run from a configuration: the data split and loaders, the networks, and the
//! sequence of phases (`train-stereo`, `train --phase 1|2|3|all`).

use std::path::{Path, PathBuf};

use super::config::TrainConfig;
use super::guard::RunError;
use super::phases::{
    Phase, PhaseReport, RunOptions, best_checkpoint, latest_checkpoint, run_phase,
};
use crate::data::loader::{Dataset, Loader, LoaderConfig, Source};
use crate::data::synth::SynthConfig;
use crate::models::system::{ResidualFlowSystem, SystemConfig};
use crate::nn::{load_module, load_module_prefixed};

/// Where the training pairs come from.
#[derive(Clone, Debug)]
pub enum DataSource {
    /// Synthetic sequences rendered on the fly from the configuration's seed.
    Synthetic,
    /// A folder: KITTI raw (`DATE/…_sync`), KITTI odometry (`sequences/`), or a
    /// KITTI-2015-layout folder (`training/`), detected by what it holds.
    Folder(PathBuf),
}

/// The synthetic generator settings a configuration implies for `phase` (its resolution, its
/// seed, the phase's speed profile: [`TrainConfig::speed_profile`]).
pub fn synth_config(cfg: &TrainConfig, phase: Phase) -> SynthConfig {
    SynthConfig {
        width: cfg.width,
        height: cfg.height,
        pairs: cfg.synth_sequences * cfg.synth_frames.max(2),
        seed: cfg.seed,
        speed_profile: cfg.speed_profile(phase),
        ..SynthConfig::default()
    }
}

fn detect_source(root: &Path) -> Result<Source, RunError> {
    if root.join("sequences").is_dir() {
        Ok(Source::Odometry {
            root: root.to_path_buf(),
            sequences: vec![],
        })
    } else if root.join("training").is_dir() || root.join("image_2").is_dir() {
        Ok(Source::SceneFlow {
            root: root.to_path_buf(),
        })
    } else if root.is_dir() {
        Ok(Source::RawDrives {
            root: root.to_path_buf(),
        })
    } else {
        Err(RunError::Io(format!("{}: not a folder", root.display())))
    }
}

/// Training and validation loaders of `phase`: groups (sequences, drives, pairs) are split by
/// `val_fraction` so no scene is in both; validation has no augmentation, consecutive frames
/// only (the training loader skips up to `frame_skip_max` frames) and carries ground truth
/// when the source has it. A `frame_skip_max` outside 1..=16 is an error. The phase matters
/// only for synthetic data (its speed profile).
pub fn loaders(
    cfg: &TrainConfig,
    source: &DataSource,
    with_gt: bool,
    phase: Phase,
) -> Result<(Loader, Loader), RunError> {
    let io = |e: &dyn std::fmt::Display| RunError::Io(e.to_string());
    let src = match source {
        DataSource::Synthetic => Source::Synthetic {
            config: synth_config(cfg, phase),
            pairs: synth_config(cfg, phase).pairs,
            cache: true,
        },
        DataSource::Folder(p) => detect_source(p)?,
    };
    let ds = Dataset::open(&[src]).map_err(|e| io(&e))?;
    // val_fraction = 0: no held-back split; validation then reports on the training pairs.
    let (train, val) = if cfg.val_fraction > 0.0 {
        ds.split(cfg.val_fraction, cfg.seed).map_err(|e| io(&e))?
    } else {
        (ds.clone(), ds)
    };
    let base = LoaderConfig {
        width: cfg.width,
        height: cfg.height,
        batch_size: cfg.batch_size,
        seed: cfg.seed,
        with_gt,
        ..LoaderConfig::default()
    };
    let train_cfg = LoaderConfig {
        flip_prob: if cfg.flip { 0.5 } else { 0.0 },
        reverse_prob: if cfg.time_reversal { 0.5 } else { 0.0 },
        frame_skip_max: cfg.frame_skip_max,
        ..base.clone()
    };
    let val_cfg = LoaderConfig {
        shuffle: false,
        drop_last: false,
        flip_prob: 0.0,
        reverse_prob: 0.0,
        with_gt: true,
        frame_skip_max: 1,
        ..base
    };
    let train = Loader::new(train, train_cfg).map_err(|e| io(&e))?;
    let val = Loader::new(val, val_cfg).map_err(|e| io(&e))?;
    Ok((train, val))
}

/// The networks of a configuration, initialised from its seed.
pub fn build_system(cfg: &TrainConfig) -> Result<ResidualFlowSystem, RunError> {
    let mut sc = SystemConfig::from_presets(
        &cfg.posenet_preset,
        &cfg.resflownet_preset,
        &cfg.stereo_preset,
    )
    .ok_or_else(|| {
        RunError::Io(format!(
            "unknown network preset (posenet {:?}, resflownet {:?}, stereo {:?}; expected full, small or tiny)",
            cfg.posenet_preset, cfg.resflownet_preset, cfg.stereo_preset
        ))
    })?;
    sc.posenet.output_scale = cfg.posenet_output_scale;
    sc.posenet.input_centering = cfg.posenet_input_centering;
    sc.posenet.antisymmetric = cfg.posenet_antisymmetric;
    sc.posenet.coord_channels = cfg.posenet_coord_channels;
    sc.posenet.init = cfg.posenet_init.weight_init();
    sc.posenet.leaky_slope = cfg.posenet_leaky_slope;
    sc.posenet.group_norm = cfg.posenet_group_norm;
    sc.posenet.cost_volume = cfg.posenet_cost_volume();
    sc.posenet.cost_volume_at_level = cfg.posenet_cost_at_level;
    if cfg.stereo_maxdisp > 0 {
        sc.stereo.maxdisp = cfg.stereo_maxdisp;
    }
    sc.stereo.refinement = cfg.stereo_refinement.config();
    sc.resflownet.zero_init_heads = cfg.resflownet_zero_init;
    sc.resflownet.input_norm = cfg.resflownet_input_norm;
    sc.resflownet.coarse_to_fine = cfg.resflownet_coarse_to_fine;
    sc.resflownet.always_project = cfg.always_project;
    sc.resflownet.in_channels = 12 + cfg.cost_volume().map_or(0, |c| c.channels());
    let mut sys = ResidualFlowSystem::new(&sc, cfg.seed);
    sys.pose_refine = cfg.pose_refinement();
    Ok(sys)
}

/// Loads phase `phase`'s best checkpoint into `sys` and sets `sys.use_residual` to what
/// those weights support: the residual flow only once ResFlowNet has been trained (phase ≥ 2).
pub fn load_phase_checkpoint(
    sys: &mut ResidualFlowSystem,
    run: &Path,
    phase: Phase,
) -> Result<PathBuf, RunError> {
    let path = best_checkpoint(run, phase);
    if phase == 0 {
        // the stereo pre-training trains only the stereo network: the file's PoseNet and
        // ResFlowNet are the seed's initialisation, so a run may change their architecture
        // after pre-training (the same seed gives the same initialisation otherwise)
        load_module_prefixed(&mut sys.stereo, &path, "stereo.")
    } else {
        load_module(sys, &path)
    }
    .map_err(|e| RunError::Io(e.to_string()))?;
    sys.use_residual = phase >= 2;
    Ok(path)
}

/// Loads the weights of the checkpoint a phase starts from: for phase `p`, the best
/// checkpoint of the latest earlier phase that has one (the stereo pre-training for phase 1).
pub fn load_previous(
    sys: &mut ResidualFlowSystem,
    run: &Path,
    phase: Phase,
) -> Result<Option<PathBuf>, RunError> {
    for prev in (0..phase).rev() {
        if best_checkpoint(run, prev).exists() {
            return load_phase_checkpoint(sys, run, prev).map(Some);
        }
    }
    Ok(None)
}

/// The training and validation loaders of a run's phases: one pair per speed profile the
/// phases use ([`TrainConfig::speed_profile`]; the synthetic pairs are cached inside a
/// loader, so phases with the same drive share them).
pub struct PhaseData {
    source: DataSource,
    with_gt: bool,
    /// Keyed by the drive (`None`: a folder, whose pairs do not depend on the phase).
    loaders: Vec<(Option<crate::data::synth::SpeedProfile>, Loader, Loader)>,
}

impl PhaseData {
    /// No loader is built until a phase asks.
    pub fn new(source: DataSource, with_gt: bool) -> Self {
        PhaseData {
            source,
            with_gt,
            loaders: Vec::new(),
        }
    }

    /// `(train, val)` for `phase`, built at the first phase with its speed profile.
    pub fn get(&mut self, cfg: &TrainConfig, phase: Phase) -> Result<(&Loader, &Loader), RunError> {
        let profile = match self.source {
            DataSource::Synthetic => Some(cfg.speed_profile(phase)),
            DataSource::Folder(_) => None,
        };
        let slot = match self.loaders.iter().position(|(p, _, _)| *p == profile) {
            Some(i) => i,
            None => {
                let (train, val) = loaders(cfg, &self.source, self.with_gt, phase)?;
                self.loaders.push((profile, train, val));
                self.loaders.len() - 1
            }
        };
        let (_, train, val) = &self.loaders[slot];
        Ok((train, val))
    }
}

/// Runs `phases` in order, each starting from the previous phase's best checkpoint (or, with
/// `opts.resume`, from its own latest checkpoint). Writes `config.toml` into the run folder.
pub fn run_phases(
    cfg: &TrainConfig,
    source: &DataSource,
    run: &Path,
    phases: &[Phase],
    opts: &RunOptions,
) -> Result<Vec<PhaseReport>, RunError> {
    std::fs::create_dir_all(run).map_err(|e| RunError::Io(format!("{}: {e}", run.display())))?;
    super::atomic::atomic_write(&run.join("config.toml"), cfg.to_toml().as_bytes())
        .map_err(|e| RunError::Io(format!("{}: {e}", run.display())))?;
    let needs_gt = cfg.use_gt_depth || cfg.use_gt_pose || phases.contains(&0);
    let mut data = PhaseData::new(source.clone(), needs_gt);
    let mut sys = build_system(cfg)?;
    let mut reports = Vec::new();
    for &phase in phases {
        let (train, val) = data.get(cfg, phase)?;
        let resume_here = opts.resume && latest_checkpoint(run, phase).exists();
        if !resume_here {
            load_previous(&mut sys, run, phase)?;
            if phase > 0 && !cfg.use_gt_depth && !best_checkpoint(run, 0).exists() {
                return Err(RunError::Io(format!(
                    "{}: no stereo checkpoint (run `resflow train-stereo --run {}` first, or set use_gt_depth = true)",
                    run.display(),
                    run.display()
                )));
            }
        }
        let r = run_phase(&mut sys, phase, cfg, train, Some(val), run, opts)?;
        let stop = r.interrupted;
        reports.push(r);
        if stop {
            break;
        }
    }
    Ok(reports)
}

/// The configuration and trained networks of a run folder: `RUN/config.toml` and the best
/// checkpoint of the latest phase that has one (phase 3, else 2, 1, then the stereo
/// pre-training).
pub fn load_trained(run: &Path) -> Result<(TrainConfig, ResidualFlowSystem, PathBuf), RunError> {
    load_trained_phase(run, None)
}

/// As [`load_trained`], with `Some(p)` the best checkpoint of phase `p` itself (0 = the
/// stereo pre-training), an error naming the file if that phase has none.
pub fn load_trained_phase(
    run: &Path,
    phase: Option<Phase>,
) -> Result<(TrainConfig, ResidualFlowSystem, PathBuf), RunError> {
    let cfg_path = run.join("config.toml");
    let cfg = TrainConfig::load(&cfg_path).map_err(|e| RunError::Io(e.to_string()))?;
    let mut sys = build_system(&cfg)?;
    if let Some(p) = phase {
        if p > 3 {
            return Err(RunError::Io(format!(
                "phase {p}: expected 0 (stereo), 1, 2 or 3"
            )));
        }
        let path = best_checkpoint(run, p);
        if !path.exists() {
            return Err(RunError::Io(format!(
                "{}: no checkpoint of phase {p} (train it with `resflow train --phase {p} --run {}`)",
                path.display(),
                run.display()
            )));
        }
        let path = load_phase_checkpoint(&mut sys, run, p)?;
        return Ok((cfg, sys, path));
    }
    match load_previous(&mut sys, run, 4)? {
        Some(p) => Ok((cfg, sys, p)),
        None => Err(RunError::Io(format!(
            "{}: no checkpoint (train it with `resflow train --run {}`)",
            run.display(),
            run.display()
        ))),
    }
}

//! Optimisers (Adam, SGD with momentum) and step learning-rate decay, as PyTorch's
//! `torch.optim.Adam`, `torch.optim.SGD` and `torch.optim.lr_scheduler.StepLR`.
//!
//! An optimiser updates the parameters of a [`Module`] (use [`Join`](super::Join) for
//! several networks) through [`Module::visit_params`], writing values in place so each
//! parameter keeps its autodiff identity. Its state is kept per parameter **name** (as
//! PyTorch keeps it per parameter), so it can be saved in the same safetensors checkpoint as the
//! model ([`OptimizerState`]) and a resumed run continues bit-exactly. Parameters without a
//! gradient (frozen, or unused this step) are skipped and their state is untouched.

use std::collections::BTreeMap;
use std::path::Path;

use super::checkpoint::{CheckpointError, OptimizerState, StateDict, StateEntry};
use super::module::Module;
use crate::tensor::{Element, Tensor};

/// What every optimiser offers.
pub trait Optimizer<T: Element>: OptimizerState<T> {
    /// One update of every parameter of `module` that has a gradient.
    fn step(&mut self, module: &mut dyn Module<T>);
    /// The current learning rate.
    fn lr(&self) -> f64;
    /// Sets the learning rate (schedules call this).
    fn set_lr(&mut self, lr: f64);
    /// Clears the gradients of `module`'s parameters (PyTorch's `zero_grad(set_to_none=True)`).
    fn zero_grad(&mut self, module: &mut dyn Module<T>) {
        module.zero_grad();
    }
}

/// Adam's hyper-parameters (PyTorch defaults but `lr`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// β1, the first-moment decay (0.9).
    pub beta1: f64,
    /// β2, the second-moment decay (0.999).
    pub beta2: f64,
    /// ε, added after the square root (1e-8).
    pub eps: f64,
    /// L2 penalty added to the gradient, `g + wd·p` (0).
    pub weight_decay: f64,
}

impl AdamConfig {
    /// The paper's settings (β1 0.9, β2 0.999, ε 1e-8) at learning rate `lr`.
    pub fn new(lr: f64) -> Self {
        AdamConfig {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Per-parameter Adam state.
#[derive(Clone, Debug)]
struct AdamSlot<T> {
    step: i64,
    m: Vec<T>,
    v: Vec<T>,
    shape: Vec<usize>,
}

/// Adam (Kingma & Ba), exactly as PyTorch's single-tensor implementation, per parameter:
/// `t += 1; m = m + (1−β1)(g − m); v = β2·v + (1−β2)·g²;
/// p −= (lr / (1−β1ᵗ)) · m / (√v / √(1−β2ᵗ) + ε)`.
pub struct Adam<T: Element = f32> {
    /// Hyper-parameters (`lr` changes with the schedule).
    pub config: AdamConfig,
    state: BTreeMap<String, AdamSlot<T>>,
}

impl<T: Element> Adam<T> {
    /// A fresh optimiser (no state yet).
    pub fn new(config: AdamConfig) -> Self {
        Adam {
            config,
            state: BTreeMap::new(),
        }
    }

    /// The step count of parameter `name` (0 if it was never updated).
    pub fn step_count(&self, name: &str) -> i64 {
        self.state.get(name).map_or(0, |s| s.step)
    }

    /// The first and second moments of parameter `name`, if it has state.
    pub fn moments(&self, name: &str) -> Option<(&[T], &[T])> {
        self.state
            .get(name)
            .map(|s| (s.m.as_slice(), s.v.as_slice()))
    }
}

impl<T: Element> Optimizer<T> for Adam<T> {
    fn step(&mut self, module: &mut dyn Module<T>) {
        let c = self.config;
        let state = &mut self.state;
        module.visit_params(&mut |name, p| {
            let Some(g) = p.grad() else { return };
            let slot = state.entry(name.to_string()).or_insert_with(|| AdamSlot {
                step: 0,
                m: vec![T::zero(); p.numel()],
                v: vec![T::zero(); p.numel()],
                shape: p.shape().to_vec(),
            });
            assert_eq!(
                slot.m.len(),
                p.numel(),
                "Adam: parameter `{name}` changed size"
            );
            slot.step += 1;
            let t = slot.step as f64;
            let bc1 = 1.0 - c.beta1.powf(t);
            let bc2 = 1.0 - c.beta2.powf(t);
            let coef = AdamStep {
                step_size: T::of(c.lr / bc1),
                bc2_sqrt: T::of(bc2.sqrt()),
                b1c: T::of(1.0 - c.beta1),
                b2: T::of(c.beta2),
                b2c: T::of(1.0 - c.beta2),
                eps: T::of(c.eps),
                wd: (c.weight_decay != 0.0).then(|| T::of(c.weight_decay)),
            };
            adam_update(p.data_mut(), g.data(), &mut slot.m, &mut slot.v, coef);
        });
    }

    fn lr(&self) -> f64 {
        self.config.lr
    }

    fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }
}

/// The constants of one Adam step (bias corrections folded in as PyTorch does).
#[derive(Clone, Copy)]
struct AdamStep<T> {
    /// `lr / (1 − β1ᵗ)`.
    step_size: T,
    /// `√(1 − β2ᵗ)`.
    bc2_sqrt: T,
    /// `1 − β1`.
    b1c: T,
    b2: T,
    /// `1 − β2`.
    b2c: T,
    eps: T,
    /// The L2 penalty, if any.
    wd: Option<T>,
}

/// Elements per task of [`adam_update`]: big enough that a task outweighs its scheduling.
const ADAM_CHUNK: usize = 1 << 15;

/// One Adam step over a parameter, in PyTorch's order of operations:
/// `g ← g + wd·p`; `m ← m + (1 − β1)(g − m)`; `v ← β2·v + (1 − β2)·g²`;
/// `p ← p − step_size · m / (√v / √(1 − β2ᵗ) + ε)`. In parallel chunks for large parameters;
/// each chunk is a loop over zipped slices, so it vectorises.
fn adam_update<T: Element>(p: &mut [T], g: &[T], m: &mut [T], v: &mut [T], c: AdamStep<T>) {
    assert!(
        g.len() == p.len() && m.len() == p.len() && v.len() == p.len(),
        "adam_update: parameter, gradient and moments differ in length"
    );
    let body = |p: &mut [T], g: &[T], m: &mut [T], v: &mut [T]| {
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let g = match c.wd {
                Some(wd) => g + wd * *p,
                None => g,
            };
            *m = *m + c.b1c * (g - *m);
            *v = *v * c.b2 + c.b2c * g * g;
            let denom = v.sqrt() / c.bc2_sqrt + c.eps;
            *p -= c.step_size * (*m / denom);
        }
    };
    if p.len() >= 2 * ADAM_CHUNK {
        use rayon::prelude::*;
        p.par_chunks_mut(ADAM_CHUNK)
            .zip(g.par_chunks(ADAM_CHUNK))
            .zip(m.par_chunks_mut(ADAM_CHUNK))
            .zip(v.par_chunks_mut(ADAM_CHUNK))
            .for_each(|(((p, g), m), v)| body(p, g, m, v));
    } else {
        body(p, g, m, v);
    }
}

fn get_float<'a, T: Element>(
    state: &'a StateDict<T>,
    name: &str,
    path: &Path,
) -> Result<&'a Tensor<T>, CheckpointError> {
    match state.get(name) {
        Some(StateEntry::Float(t)) => Ok(t),
        Some(StateEntry::Int(_)) => Err(CheckpointError::Dtype {
            name: name.to_string(),
            path: path.to_path_buf(),
            expected: "a float tensor".into(),
            found: "an integer".into(),
        }),
        None => Err(CheckpointError::Missing {
            name: name.to_string(),
            path: path.to_path_buf(),
        }),
    }
}

impl<T: Element> OptimizerState<T> for Adam<T> {
    /// `adam.step.<p>` (I64), `adam.m.<p>`, `adam.v.<p>` for every parameter with state.
    fn state_entries(&self) -> StateDict<T> {
        let mut out = BTreeMap::new();
        for (n, s) in &self.state {
            out.insert(format!("adam.step.{n}"), StateEntry::Int(s.step));
            out.insert(
                format!("adam.m.{n}"),
                StateEntry::Float(Tensor::from_vec(s.m.clone(), &s.shape)),
            );
            out.insert(
                format!("adam.v.{n}"),
                StateEntry::Float(Tensor::from_vec(s.v.clone(), &s.shape)),
            );
        }
        out
    }

    fn load_state_entries(
        &mut self,
        state: &StateDict<T>,
        path: &Path,
    ) -> Result<(), CheckpointError> {
        let mut new = BTreeMap::new();
        for (k, e) in state {
            let Some(name) = k.strip_prefix("adam.step.") else {
                continue;
            };
            let StateEntry::Int(step) = e else {
                return Err(CheckpointError::Dtype {
                    name: k.clone(),
                    path: path.to_path_buf(),
                    expected: "an I64 scalar".into(),
                    found: "a float tensor".into(),
                });
            };
            let m = get_float(state, &format!("adam.m.{name}"), path)?;
            let v = get_float(state, &format!("adam.v.{name}"), path)?;
            if m.shape() != v.shape() {
                return Err(CheckpointError::Shape {
                    name: format!("adam.v.{name}"),
                    path: path.to_path_buf(),
                    expected: m.shape().to_vec(),
                    found: v.shape().to_vec(),
                });
            }
            new.insert(
                name.to_string(),
                AdamSlot {
                    step: *step,
                    m: m.to_vec(),
                    v: v.to_vec(),
                    shape: m.shape().to_vec(),
                },
            );
        }
        self.state = new;
        Ok(())
    }
}

/// SGD's hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SgdConfig {
    /// Learning rate.
    pub lr: f64,
    /// Momentum μ (0 = plain SGD).
    pub momentum: f64,
    /// Dampening of the gradient in the momentum buffer (0).
    pub dampening: f64,
    /// L2 penalty added to the gradient (0).
    pub weight_decay: f64,
    /// Nesterov momentum.
    pub nesterov: bool,
}

impl SgdConfig {
    /// SGD with momentum `momentum` at learning rate `lr`.
    pub fn new(lr: f64, momentum: f64) -> Self {
        SgdConfig {
            lr,
            momentum,
            dampening: 0.0,
            weight_decay: 0.0,
            nesterov: false,
        }
    }
}

/// SGD with momentum, as PyTorch: `b = g` on the first step, then `b = μb + (1−dampening)g`;
/// `p −= lr·b` (or `lr·(g + μb)` with Nesterov).
pub struct Sgd<T: Element = f32> {
    /// Hyper-parameters.
    pub config: SgdConfig,
    buf: BTreeMap<String, Tensor<T>>,
}

impl<T: Element> Sgd<T> {
    /// A fresh optimiser.
    pub fn new(config: SgdConfig) -> Self {
        Sgd {
            config,
            buf: BTreeMap::new(),
        }
    }
}

impl<T: Element> Optimizer<T> for Sgd<T> {
    fn step(&mut self, module: &mut dyn Module<T>) {
        let c = self.config;
        let bufs = &mut self.buf;
        module.visit_params(&mut |name, p| {
            let Some(g) = p.grad() else { return };
            let mut d: Vec<T> = g.to_vec();
            if c.weight_decay != 0.0 {
                for (di, pi) in d.iter_mut().zip(p.data()) {
                    *di += T::of(c.weight_decay) * *pi;
                }
            }
            if c.momentum != 0.0 {
                let (mu, damp) = (T::of(c.momentum), T::of(1.0 - c.dampening));
                let b = match bufs.get_mut(name) {
                    None => {
                        bufs.insert(name.to_string(), Tensor::from_vec(d.clone(), p.shape()));
                        bufs.get_mut(name).expect("just inserted")
                    }
                    Some(b) => {
                        for (bi, di) in b.data_mut().iter_mut().zip(&d) {
                            *bi = *bi * mu + damp * *di;
                        }
                        b
                    }
                };
                if c.nesterov {
                    for (di, bi) in d.iter_mut().zip(b.data()) {
                        *di += mu * *bi;
                    }
                } else {
                    d.copy_from_slice(b.data());
                }
            }
            let lr = T::of(c.lr);
            for (pi, di) in p.data_mut().iter_mut().zip(&d) {
                *pi -= lr * *di;
            }
        });
    }

    fn lr(&self) -> f64 {
        self.config.lr
    }

    fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }
}

impl<T: Element> OptimizerState<T> for Sgd<T> {
    /// `sgd.momentum.<p>` for every parameter with a momentum buffer.
    fn state_entries(&self) -> StateDict<T> {
        self.buf
            .iter()
            .map(|(n, b)| (format!("sgd.momentum.{n}"), StateEntry::Float(b.detach())))
            .collect()
    }

    fn load_state_entries(
        &mut self,
        state: &StateDict<T>,
        path: &Path,
    ) -> Result<(), CheckpointError> {
        let mut new = BTreeMap::new();
        for k in state.keys() {
            if let Some(name) = k.strip_prefix("sgd.momentum.") {
                let t = get_float(state, k, path)?;
                new.insert(name.to_string(), Tensor::from_vec(t.to_vec(), t.shape()));
            }
        }
        self.buf = new;
        Ok(())
    }
}

/// Step decay: `lr(epoch) = base_lr · gamma^⌊epoch / step_epochs⌋` (PyTorch's `StepLR`); the
/// paper halves every 30 epochs (`gamma` 0.5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepLr {
    /// The learning rate of epoch 0.
    pub base_lr: f64,
    /// Epochs between decays.
    pub step_epochs: usize,
    /// Factor per decay.
    pub gamma: f64,
}

impl StepLr {
    /// Halves `base_lr` every `step_epochs` epochs.
    pub fn halving(base_lr: f64, step_epochs: usize) -> Self {
        StepLr {
            base_lr,
            step_epochs,
            gamma: 0.5,
        }
    }

    /// The learning rate during `epoch` (0-based).
    pub fn lr_at(&self, epoch: usize) -> f64 {
        assert!(self.step_epochs > 0, "StepLr: step_epochs must be positive");
        self.base_lr * self.gamma.powi((epoch / self.step_epochs) as i32)
    }

    /// Sets `opt`'s learning rate for `epoch`.
    pub fn apply<T: Element>(&self, opt: &mut dyn Optimizer<T>, epoch: usize) {
        opt.set_lr(self.lr_at(epoch));
    }
}

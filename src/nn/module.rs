//! The [`Module`] trait: named, hierarchical parameters and buffers, train/eval mode, freezing.
//!
//! A module exposes everything it owns through one method, [`Module::visit`], which calls a
//! [`Visitor`] with each parameter, float buffer (BatchNorm running statistics), integer
//! counter (`num_batches_tracked`) and training flag, under dotted PyTorch-style names
//! (`encoder.layer1.0.c1.0.weight`). Every other operation — parameter counts, `train()` /
//! `eval()`, freezing, zeroing gradients, checkpoints, optimisers — is written once on top of
//! it. Names are chosen so that they equal the PyTorch reference modules' `state_dict()` keys.

use crate::tensor::{Element, Tensor};

/// Receives what a module owns, with full dotted names. Every method has a no-op default, so a
/// visitor implements only what it needs.
pub trait Visitor<T: Element> {
    /// A trainable parameter (a leaf tensor that requires grad unless frozen).
    fn param(&mut self, _name: &str, _t: &mut Tensor<T>) {}
    /// A float buffer: state that is saved but not trained (BatchNorm `running_mean`, `running_var`).
    fn buffer(&mut self, _name: &str, _t: &mut Tensor<T>) {}
    /// An integer buffer (BatchNorm `num_batches_tracked`, an `I64` scalar in PyTorch files).
    fn counter(&mut self, _name: &str, _c: &mut i64) {}
    /// A train/eval flag of a module whose forward depends on the mode.
    fn training_flag(&mut self, _flag: &mut bool) {}
}

/// The full name of a child `name` under `prefix` (`prefix` is empty or ends with `.`).
pub fn child(prefix: &str, name: &str) -> String {
    format!("{prefix}{name}.")
}

/// Something that owns named parameters and buffers.
///
/// Implement [`Module::visit`]; all other methods are provided. `forward` is not part of the
/// trait because the networks' signatures differ (see [`Layer`](super::Layer) for
/// single-input, single-output layers).
pub trait Module<T: Element = f32> {
    /// Calls `v` with every parameter, buffer, counter and training flag, each name prefixed by
    /// `prefix` (empty, or ending with `.`). Children are visited with [`child`]`(prefix, name)`.
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>);

    /// Calls `f(name, param)` for every parameter, in a fixed order.
    fn visit_params(&mut self, f: &mut dyn FnMut(&str, &mut Tensor<T>)) {
        struct P<'a, T: Element>(&'a mut dyn FnMut(&str, &mut Tensor<T>));
        impl<T: Element> Visitor<T> for P<'_, T> {
            fn param(&mut self, name: &str, t: &mut Tensor<T>) {
                (self.0)(name, t)
            }
        }
        self.visit("", &mut P(f));
    }

    /// Calls `f(name, buffer)` for every float buffer.
    fn visit_buffers(&mut self, f: &mut dyn FnMut(&str, &mut Tensor<T>)) {
        struct B<'a, T: Element>(&'a mut dyn FnMut(&str, &mut Tensor<T>));
        impl<T: Element> Visitor<T> for B<'_, T> {
            fn buffer(&mut self, name: &str, t: &mut Tensor<T>) {
                (self.0)(name, t)
            }
        }
        self.visit("", &mut B(f));
    }

    /// `(name, parameter)` pairs. The tensors are cheap clones that share the parameters'
    /// autodiff identity (so `.grad()` works on them), but writes must go through
    /// [`Module::visit_params`].
    fn named_parameters(&mut self) -> Vec<(String, Tensor<T>)> {
        let mut out = Vec::new();
        self.visit_params(&mut |n, t| out.push((n.to_string(), t.clone())));
        out
    }

    /// Parameter names in visiting order.
    fn param_names(&mut self) -> Vec<String> {
        let mut out = Vec::new();
        self.visit_params(&mut |n, _| out.push(n.to_string()));
        out
    }

    /// Number of scalar parameters (PyTorch's `sum(p.numel() for p in m.parameters())`).
    fn param_count(&mut self) -> usize {
        let mut n = 0;
        self.visit_params(&mut |_, t| n += t.numel());
        n
    }

    /// Number of scalar parameters that currently require grad.
    fn trainable_param_count(&mut self) -> usize {
        let mut n = 0;
        self.visit_params(&mut |_, t| {
            if t.is_grad_leaf() {
                n += t.numel()
            }
        });
        n
    }

    /// Switches every mode-dependent sub-module to training (`true`) or evaluation mode.
    fn set_training(&mut self, on: bool) {
        struct M(bool);
        impl<T: Element> Visitor<T> for M {
            fn training_flag(&mut self, flag: &mut bool) {
                *flag = self.0;
            }
        }
        self.visit("", &mut M(on));
    }

    /// Training mode (BatchNorm uses batch statistics and updates its running statistics).
    fn train(&mut self) {
        self.set_training(true);
    }

    /// Evaluation mode (BatchNorm uses its running statistics).
    fn eval(&mut self) {
        self.set_training(false);
    }

    /// Whether any mode-dependent sub-module is in training mode.
    fn is_training(&mut self) -> bool {
        struct M(bool);
        impl<T: Element> Visitor<T> for M {
            fn training_flag(&mut self, flag: &mut bool) {
                self.0 |= *flag;
            }
        }
        let mut m = M(false);
        self.visit("", &mut m);
        m.0
    }

    /// Freezes (`false`) or unfreezes (`true`) every parameter. Freezing drops accumulated
    /// gradients; a frozen parameter is a constant to the tape and optimisers skip it.
    fn set_requires_grad(&mut self, on: bool) {
        self.visit_params(&mut |_, t| t.set_requires_grad(on));
    }

    /// Clears every parameter's accumulated gradient.
    fn zero_grad(&mut self) {
        self.visit_params(&mut |_, t| t.zero_grad());
    }
}

/// Several modules seen as one, each under its own name prefix (for example
/// `posenet.` and `resflownet.`), so that one optimiser or one checkpoint covers them all.
pub struct Join<'a, T: Element = f32> {
    parts: Vec<(String, &'a mut dyn Module<T>)>,
}

impl<'a, T: Element> Join<'a, T> {
    /// No parts yet.
    pub fn new() -> Self {
        Join { parts: Vec::new() }
    }

    /// Adds `module` under `name` (its names become `name.<inner>`; an empty name adds none).
    pub fn with(mut self, name: &str, module: &'a mut dyn Module<T>) -> Self {
        self.parts.push((name.to_string(), module));
        self
    }
}

impl<T: Element> Default for Join<'_, T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Element> Module<T> for Join<'_, T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        for (name, m) in &mut self.parts {
            if name.is_empty() {
                m.visit(prefix, v);
            } else {
                m.visit(&child(prefix, name), v);
            }
        }
    }
}

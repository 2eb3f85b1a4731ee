//! The reverse-mode tape.
//!
//! Every differentiable op that has an input needing gradient appends one `Node` — a typed
//! `Op` with the ids of its inputs — to the thread-local tape of its element type (a Wengert
//! list). [`Tensor::backward`] takes the whole tape, walks it once in reverse, calls each op's
//! backward (an exhaustive `match`), and frees each node's saved tensors and its upstream
//! gradient as soon as they are consumed. No graph outlives its step: after `backward()` the
//! tape is empty, and inside [`no_grad`] nothing is recorded.

use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use super::ops::Op;
use super::{Element, Tensor};

static NEXT_TAPE_ID: AtomicU64 = AtomicU64::new(1);

thread_local! {
    static GRAD_ENABLED: Cell<bool> = const { Cell::new(true) };
}

/// Whether ops on this thread currently record onto the tape.
pub fn is_grad_enabled() -> bool {
    GRAD_ENABLED.with(|g| g.get())
}

/// Runs `f` with recording switched off (PyTorch's `torch.no_grad()`): results carry no graph.
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    let _guard = NoGradGuard::new();
    f()
}

/// While alive, nothing is recorded on this thread; restores the previous state on drop.
pub struct NoGradGuard {
    prev: bool,
}

impl NoGradGuard {
    /// Switches recording off until the guard is dropped.
    #[allow(clippy::new_without_default)]
    pub fn new() -> Self {
        let prev = GRAD_ENABLED.with(|g| g.replace(false));
        NoGradGuard { prev }
    }
}

impl Drop for NoGradGuard {
    fn drop(&mut self) {
        GRAD_ENABLED.with(|g| g.set(self.prev));
    }
}

/// The gradient cell of a leaf that requires grad (a parameter or a user input).
/// It outlives the tape, so `.grad()` can be read after `backward()`.
pub struct Leaf<T: Element> {
    grad: Mutex<Option<Tensor<T>>>,
    /// Where this leaf sits on the current tape (tape id, node id), if it was used this step.
    node: Mutex<Option<(u64, usize)>>,
}

impl<T: Element> Leaf<T> {
    pub(crate) fn new() -> Self {
        Leaf {
            grad: Mutex::new(None),
            node: Mutex::new(None),
        }
    }
    /// Adds `g` into the accumulated gradient (in place once a gradient exists).
    pub(crate) fn accumulate(&self, g: Tensor<T>) {
        let mut slot = self.grad.lock().expect("leaf gradient lock poisoned");
        match slot.as_mut() {
            None => *slot = Some(g.detach()),
            Some(acc) => acc.add_assign_(&g),
        }
    }
    pub(crate) fn grad(&self) -> Option<Tensor<T>> {
        self.grad
            .lock()
            .expect("leaf gradient lock poisoned")
            .clone()
    }
    pub(crate) fn set_grad(&self, g: Option<Tensor<T>>) {
        *self.grad.lock().expect("leaf gradient lock poisoned") = g;
    }
}

/// How a tensor takes part in autodiff.
#[derive(Clone)]
pub(crate) enum GradState<T: Element> {
    /// A constant: no gradient flows to it.
    None,
    /// A leaf that requires grad.
    Leaf(Arc<Leaf<T>>),
    /// The output of a recorded op: node `id` on tape `tape`.
    Node { tape: u64, id: usize },
}

/// One recorded step: the op (with what it saved for backward), its inputs' node ids
/// (`None` for inputs that need no gradient) and its output shape.
pub(crate) struct Node<T: Element> {
    op: Op<T>,
    inputs: Vec<Option<usize>>,
    shape: Vec<usize>,
}

/// The Wengert list of one element type on one thread.
pub struct Tape<T: Element> {
    id: u64,
    nodes: Vec<Node<T>>,
}

impl<T: Element> Default for Tape<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Element> Tape<T> {
    /// An empty tape with a fresh id.
    pub fn new() -> Self {
        Tape {
            id: NEXT_TAPE_ID.fetch_add(1, Ordering::Relaxed),
            nodes: Vec::new(),
        }
    }

    /// Number of recorded nodes (leaves included).
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Whether nothing is recorded.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    fn node_of(&mut self, t: &Tensor<T>) -> Option<usize> {
        match &t.grad {
            GradState::None => None,
            GradState::Leaf(leaf) => {
                let mut slot = leaf.node.lock().expect("leaf lock poisoned");
                match *slot {
                    Some((tape, id)) if tape == self.id => Some(id),
                    _ => {
                        self.nodes.push(Node {
                            op: Op::Leaf(leaf.clone()),
                            inputs: vec![],
                            shape: t.shape().to_vec(),
                        });
                        let id = self.nodes.len() - 1;
                        *slot = Some((self.id, id));
                        Some(id)
                    }
                }
            }
            GradState::Node { tape, id } => {
                assert!(
                    *tape == self.id,
                    "autograd: a tensor of shape {:?} belongs to a graph that backward() already consumed \
                     (or that was cleared); detach() it to use it as a constant",
                    t.shape()
                );
                Some(*id)
            }
        }
    }
}

/// Discards everything recorded on this thread for element type `T` (e.g. after a forward pass
/// that will never be followed by `backward()`). Tensors from the discarded graph become invalid
/// as op inputs until detached.
pub fn clear_tape<T: Element>() {
    T::with_tape(|t| *t = Tape::new());
}

/// Number of nodes currently recorded on this thread's `T` tape.
pub fn tape_len<T: Element>() -> usize {
    T::with_tape(|t| t.len())
}

/// Records an op whose output has `shape`, if recording is on and any input needs gradient.
/// `op` is only built (and only then saves its tensors) when the node is recorded.
pub(crate) fn record<T: Element>(
    inputs: &[&Tensor<T>],
    shape: &[usize],
    op: impl FnOnce() -> Op<T>,
) -> GradState<T> {
    if !is_grad_enabled() || inputs.iter().all(|t| matches!(t.grad, GradState::None)) {
        return GradState::None;
    }
    T::with_tape(|tape| {
        let ids: Vec<Option<usize>> = inputs.iter().map(|t| tape.node_of(t)).collect();
        tape.nodes.push(Node {
            op: op(),
            inputs: ids,
            shape: shape.to_vec(),
        });
        GradState::Node {
            tape: tape.id,
            id: tape.nodes.len() - 1,
        }
    })
}

/// Back-propagates `seed` (the gradient of some scalar w.r.t. `root`) through the tape,
/// consuming it. Gradients of leaves are accumulated into their cells.
pub(crate) fn backward<T: Element>(root: &Tensor<T>, seed: Tensor<T>) {
    assert_eq!(
        root.shape(),
        seed.shape(),
        "backward_with: gradient shape {:?} does not match the tensor's shape {:?}",
        seed.shape(),
        root.shape()
    );
    let (tape_id, root_id) = match &root.grad {
        GradState::None => panic!(
            "backward: tensor of shape {:?} does not require grad (no input of its graph requires grad, \
             or it was computed under no_grad)",
            root.shape()
        ),
        GradState::Leaf(leaf) => {
            leaf.accumulate(seed);
            return;
        }
        GradState::Node { tape, id } => (*tape, *id),
    };
    let mut nodes = T::with_tape(|t| {
        assert!(
            t.id == tape_id,
            "backward: this tensor's graph was already consumed by an earlier backward() (or cleared)"
        );
        std::mem::take(t).nodes
    });
    let _no_grad = NoGradGuard::new();
    nodes.truncate(root_id + 1);
    let mut grads: Vec<Option<Tensor<T>>> = (0..nodes.len()).map(|_| None).collect();
    grads[root_id] = Some(seed.detach());
    while let Some(node) = nodes.pop() {
        let i = nodes.len();
        let Some(g) = grads[i].take() else { continue };
        let Node { op, inputs, .. } = node;
        match op {
            Op::Leaf(leaf) => leaf.accumulate(g),
            op => {
                let needs: Vec<bool> = inputs.iter().map(Option::is_some).collect();
                let input_grads = op.backward(&g, &needs);
                drop(g);
                assert_eq!(
                    input_grads.len(),
                    inputs.len(),
                    "autograd: an op's backward returned the wrong number of gradients"
                );
                for (input, gi) in inputs.iter().zip(input_grads) {
                    if let (Some(j), Some(gi)) = (input, gi) {
                        assert_eq!(
                            gi.shape(),
                            &nodes[*j].shape[..],
                            "autograd: a backward produced a gradient of shape {:?} for an input of shape {:?}",
                            gi.shape(),
                            nodes[*j].shape
                        );
                        match &mut grads[*j] {
                            None => grads[*j] = Some(gi),
                            Some(acc) => acc.add_assign_(&gi),
                        }
                    }
                }
            }
        }
    }
}

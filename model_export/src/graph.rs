//! The exporter's float network: a list of nodes in execution order (convolutions and fully connected
//! layers with fused ReLU, element-wise add and mul, global average pool, tabulated activations,
//! channel concatenation, recurrent state), a reference interpreter in plain `f32` that runs it on
//! HWC tensors exactly as the trainer's network, and the per-node value ranges that calibrate its
//! quantisation ([`crate::lower`] turns it into a blob).
//!
//! Inputs are the deployed step's real values; each input's normalisation (`clamp((x − offset) · gain,
//! ±clip)` per element) is part of the graph, so the float graph and the blob see the same inputs.

use thiserror::Error;

use crate::quantize::{ActQuant, Activation};

/// Index of a node in its [`Graph`].
pub type NodeId = usize;

/// A graph that cannot be built or run.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum GraphError {
    /// Operand shapes that do not fit the op.
    #[error("node {node} ({op}): {why}")]
    Shape {
        /// Node being added.
        node: NodeId,
        /// Op name.
        op: &'static str,
        /// What does not fit.
        why: String,
    },
    /// Inputs of the wrong number or length.
    #[error("graph inputs: {0}")]
    Inputs(String),
}

/// What a node computes.
#[derive(Clone, Debug, PartialEq)]
pub enum Op {
    /// Network input `index`, normalised by `norm` (`(offset, gain, clip)` per element, or one for all).
    Input {
        /// Position among the network inputs.
        index: usize,
        /// Normalisation triples.
        norm: Vec<(f32, f32, f32)>,
    },
    /// Recurrent state: the value its update node had at the end of the previous step (0 at first).
    State,
    /// Convolution over HWC; weights `[out][kh][kw][in / groups]`, symmetric zero padding `pad`.
    Conv {
        /// Input.
        x: NodeId,
        /// Weights.
        w: Vec<f32>,
        /// Bias per output channel.
        b: Vec<f32>,
        /// Kernel height, width.
        kernel: [usize; 2],
        /// Stride height, width.
        stride: [usize; 2],
        /// Zero padding top/bottom, left/right.
        pad: [usize; 2],
        /// Channel groups (depthwise: the channel count).
        groups: usize,
        /// ReLU after the bias.
        relu: bool,
    },
    /// Fully connected layer on the flattened input; weights `[out][in]`.
    Fc {
        /// Input.
        x: NodeId,
        /// Weights.
        w: Vec<f32>,
        /// Bias.
        b: Vec<f32>,
        /// ReLU after the bias.
        relu: bool,
    },
    /// `a + b`, same shapes.
    Add(NodeId, NodeId),
    /// `a · b`, same shapes, or `b` of `[1, 1, c]` scaling every pixel.
    Mul(NodeId, NodeId),
    /// Mean over height and width.
    GlobalAvgPool(NodeId),
    /// An element-wise function (a LUT in the blob).
    Act(NodeId, Activation),
    /// Channels of `a` then of `b`.
    Concat(NodeId, NodeId),
}

impl Op {
    /// A short name of the op's kind (`conv`, `depthwise`, `fc`, `add`, `mul`, `pool`, `silu`,
    /// `sigmoid`, `tanh`, `one_minus`, `concat`, `input`, `state`).
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Input { .. } => "input",
            Self::State => "state",
            Self::Conv { groups, .. } if *groups > 1 => "depthwise",
            Self::Conv { .. } => "conv",
            Self::Fc { .. } => "fc",
            Self::Add(..) => "add",
            Self::Mul(..) => "mul",
            Self::GlobalAvgPool(_) => "pool",
            Self::Act(_, Activation::Silu) => "silu",
            Self::Act(_, Activation::Sigmoid) => "sigmoid",
            Self::Act(_, Activation::Tanh) => "tanh",
            Self::Act(_, Activation::OneMinus) => "one_minus",
            Self::Concat(..) => "concat",
        }
    }
}

/// A node: its op and output shape `[h, w, c]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Node {
    /// What it computes.
    pub op: Op,
    /// Output shape, HWC.
    pub hwc: [usize; 3],
    /// Quantisation fixed by construction instead of calibration (inputs with an exact grid, state,
    /// sigmoid and tanh outputs).
    pub fixed: Option<ActQuant>,
}

impl Node {
    /// Number of output values.
    pub fn len(&self) -> usize {
        self.hwc.iter().product()
    }

    /// Whether the output is empty (never, for a node a builder accepted).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A float network (see the module docs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Graph {
    /// Nodes in execution order.
    pub nodes: Vec<Node>,
    /// `(state node, node whose value it takes for the next step)`.
    pub state_updates: Vec<(NodeId, NodeId)>,
    /// The output node.
    pub output: NodeId,
}

/// Values of every recurrent state between steps.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GraphState {
    values: Vec<Option<Vec<f32>>>,
}

/// Calibrated value range of every node, and of each of its channels.
#[derive(Clone, Debug, PartialEq)]
pub struct Ranges {
    /// Smallest value seen per node.
    pub lo: Vec<f32>,
    /// Largest value seen per node.
    pub hi: Vec<f32>,
    /// Smallest value seen per node and channel.
    pub channel_lo: Vec<Vec<f32>>,
    /// Largest value seen per node and channel.
    pub channel_hi: Vec<Vec<f32>>,
}

impl Ranges {
    /// Empty ranges for `graph`.
    pub fn new(graph: &Graph) -> Self {
        let n = graph.nodes.len();
        let per_channel = |v: f32| graph.nodes.iter().map(|node| vec![v; node.hwc[2]]).collect();
        Self {
            lo: vec![f32::INFINITY; n],
            hi: vec![f32::NEG_INFINITY; n],
            channel_lo: per_channel(f32::INFINITY),
            channel_hi: per_channel(f32::NEG_INFINITY),
        }
    }

    /// Widens the ranges by one step's node values (HWC, channels innermost).
    pub fn observe(&mut self, values: &[Vec<f32>]) {
        for (id, v) in values.iter().enumerate().take(self.lo.len()) {
            let (lo, hi) = (&mut self.channel_lo[id], &mut self.channel_hi[id]);
            for pixel in v.chunks_exact(lo.len().max(1)) {
                for ((lo, hi), &x) in lo.iter_mut().zip(hi.iter_mut()).zip(pixel) {
                    *lo = lo.min(x);
                    *hi = hi.max(x);
                }
            }
            self.lo[id] = lo.iter().copied().fold(self.lo[id], f32::min);
            self.hi[id] = hi.iter().copied().fold(self.hi[id], f32::max);
        }
    }

    /// The quantisation of node `id`: its fixed one, or the calibrated range (a node never seen gets
    /// `[-1, 1]`).
    pub fn quant(&self, graph: &Graph, id: NodeId) -> ActQuant {
        if let Some(q) = graph.nodes[id].fixed {
            return q;
        }
        if self.lo[id] <= self.hi[id] {
            ActQuant::from_range(self.lo[id], self.hi[id])
        } else {
            ActQuant::from_range(-1.0, 1.0)
        }
    }
}

impl Graph {
    fn push(&mut self, op: Op, hwc: [usize; 3]) -> NodeId {
        self.nodes.push(Node { op, hwc, fixed: None });
        self.nodes.len() - 1
    }

    fn shape_error(&self, op: &'static str, why: String) -> GraphError {
        GraphError::Shape { node: self.nodes.len(), op, why }
    }

    fn hwc(&self, id: NodeId) -> Result<[usize; 3], GraphError> {
        self.nodes.get(id).map(|n| n.hwc).ok_or_else(|| self.shape_error("operand", format!("no node {id}")))
    }

    /// Network input number `index` of shape `hwc`, normalised by `norm` (one triple, or one per value).
    pub fn input(&mut self, index: usize, hwc: [usize; 3], norm: Vec<(f32, f32, f32)>) -> Result<NodeId, GraphError> {
        let len = hwc.iter().product::<usize>();
        if len == 0 || !(norm.is_empty() || norm.len() == 1 || norm.len() == len) {
            return Err(self.shape_error("input", format!("{len} values, {} normalisation triples", norm.len())));
        }
        Ok(self.push(Op::Input { index, norm }, hwc))
    }

    /// Recurrent state of shape `hwc`; give it its next value with [`Graph::update_state`].
    pub fn state(&mut self, hwc: [usize; 3]) -> NodeId {
        self.push(Op::State, hwc)
    }

    /// After each step, `state` takes the value of `value` (same shape).
    pub fn update_state(&mut self, state: NodeId, value: NodeId) -> Result<(), GraphError> {
        let ok = self.nodes.get(state).is_some_and(|n| n.op == Op::State) && self.hwc(value)? == self.hwc(state)?;
        if !ok {
            return Err(self.shape_error("state update", format!("node {value} cannot update {state}")));
        }
        self.state_updates.push((state, value));
        Ok(())
    }

    /// Fixes the quantisation of `node` (instead of calibrating it).
    pub fn fix_quant(&mut self, node: NodeId, q: ActQuant) {
        if let Some(n) = self.nodes.get_mut(node) {
            n.fixed = Some(q);
        }
    }

    /// A convolution (see [`Op::Conv`]); output size `(in + 2·pad − kernel) / stride + 1`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv(
        &mut self,
        x: NodeId,
        w: Vec<f32>,
        b: Vec<f32>,
        kernel: [usize; 2],
        stride: [usize; 2],
        pad: [usize; 2],
        groups: usize,
        relu: bool,
    ) -> Result<NodeId, GraphError> {
        let [h, wd, c] = self.hwc(x)?;
        let oc = b.len();
        let ok = groups >= 1
            && c.is_multiple_of(groups)
            && oc.is_multiple_of(groups)
            && kernel.iter().chain(&stride).all(|&v| v >= 1)
            && h + 2 * pad[0] >= kernel[0]
            && wd + 2 * pad[1] >= kernel[1]
            && w.len() == oc * kernel[0] * kernel[1] * (c / groups);
        if !ok {
            return Err(self.shape_error(
                "conv",
                format!("input {h}×{wd}×{c}, {oc} outputs, kernel {kernel:?}, groups {groups}, {} weights", w.len()),
            ));
        }
        let out = [(h + 2 * pad[0] - kernel[0]) / stride[0] + 1, (wd + 2 * pad[1] - kernel[1]) / stride[1] + 1, oc];
        Ok(self.push(Op::Conv { x, w, b, kernel, stride, pad, groups, relu }, out))
    }

    /// A fully connected layer (see [`Op::Fc`]).
    pub fn fc(&mut self, x: NodeId, w: Vec<f32>, b: Vec<f32>, relu: bool) -> Result<NodeId, GraphError> {
        let n_in = self.hwc(x)?.iter().product::<usize>();
        if b.is_empty() || w.len() != n_in * b.len() {
            return Err(self.shape_error("fc", format!("{n_in} inputs, {} outputs, {} weights", b.len(), w.len())));
        }
        let oc = b.len();
        Ok(self.push(Op::Fc { x, w, b, relu }, [1, 1, oc]))
    }

    /// `a + b`.
    pub fn add(&mut self, a: NodeId, b: NodeId) -> Result<NodeId, GraphError> {
        let (sa, sb) = (self.hwc(a)?, self.hwc(b)?);
        if sa != sb {
            return Err(self.shape_error("add", format!("{sa:?} + {sb:?}")));
        }
        Ok(self.push(Op::Add(a, b), sa))
    }

    /// `a · b` (`b` the same shape or `[1, 1, c]`).
    pub fn mul(&mut self, a: NodeId, b: NodeId) -> Result<NodeId, GraphError> {
        let (sa, sb) = (self.hwc(a)?, self.hwc(b)?);
        if sa != sb && sb != [1, 1, sa[2]] {
            return Err(self.shape_error("mul", format!("{sa:?} · {sb:?}")));
        }
        Ok(self.push(Op::Mul(a, b), sa))
    }

    /// Mean over height and width.
    pub fn global_avg_pool(&mut self, x: NodeId) -> Result<NodeId, GraphError> {
        let [_, _, c] = self.hwc(x)?;
        Ok(self.push(Op::GlobalAvgPool(x), [1, 1, c]))
    }

    /// `f(x)` element-wise; sigmoid, tanh and `1 − x` get their fixed output quantisation.
    pub fn act(&mut self, x: NodeId, f: Activation) -> Result<NodeId, GraphError> {
        let hwc = self.hwc(x)?;
        let id = self.push(Op::Act(x, f), hwc);
        self.nodes[id].fixed = f.fixed_output_quant();
        Ok(id)
    }

    /// Channels of `a` then `b` (same height and width).
    pub fn concat(&mut self, a: NodeId, b: NodeId) -> Result<NodeId, GraphError> {
        let (sa, sb) = (self.hwc(a)?, self.hwc(b)?);
        if sa[..2] != sb[..2] {
            return Err(self.shape_error("concat", format!("{sa:?} ‖ {sb:?}")));
        }
        Ok(self.push(Op::Concat(a, b), [sa[0], sa[1], sa[2] + sb[2]]))
    }

    /// Number of network inputs.
    pub fn n_inputs(&self) -> usize {
        self.nodes.iter().filter(|n| matches!(n.op, Op::Input { .. })).count()
    }

    /// A fresh recurrent state (every state 0).
    pub fn initial_state(&self) -> GraphState {
        GraphState { values: vec![None; self.nodes.len()] }
    }

    /// One step: `inputs[k]` (real values, before normalisation) into input `k`; returns every node's
    /// value and advances `state`.
    pub fn run(&self, inputs: &[&[f32]], state: &mut GraphState) -> Result<Vec<Vec<f32>>, GraphError> {
        self.run_with(inputs, state, &|_| None)
    }

    /// [`Graph::run`] with the output of every node `id` for which `fake_quant(id)` is `Some(q)`
    /// rounded to `q`'s int8 grid (simulated quantisation, to find the layers that lose most).
    pub fn run_with(
        &self,
        inputs: &[&[f32]],
        state: &mut GraphState,
        fake_quant: &dyn Fn(NodeId) -> Option<ActQuant>,
    ) -> Result<Vec<Vec<f32>>, GraphError> {
        if inputs.len() != self.n_inputs() {
            return Err(GraphError::Inputs(format!("{} given, the graph has {}", inputs.len(), self.n_inputs())));
        }
        state.values.resize(self.nodes.len(), None);
        let mut v: Vec<Vec<f32>> = Vec::with_capacity(self.nodes.len());
        for (id, node) in self.nodes.iter().enumerate() {
            let value = match &node.op {
                Op::Input { index, norm } => {
                    let x = inputs[*index];
                    if x.len() != node.len() {
                        return Err(GraphError::Inputs(format!(
                            "input {index}: {} values, {} expected",
                            x.len(),
                            node.len()
                        )));
                    }
                    x.iter().enumerate().map(|(i, &x)| normalise(norm, i, x)).collect()
                }
                Op::State => state.values[id].clone().unwrap_or_else(|| vec![0.0; node.len()]),
                Op::Conv { x, w, b, kernel, stride, pad, groups, relu } => {
                    conv(&v[*x], self.nodes[*x].hwc, node.hwc, w, b, *kernel, *stride, *pad, *groups, *relu)
                }
                Op::Fc { x, w, b, relu } => {
                    let x = &v[*x];
                    b.iter()
                        .zip(w.chunks_exact(x.len()))
                        .map(|(b, row)| relu_if(*relu, b + row.iter().zip(x).map(|(w, x)| w * x).sum::<f32>()))
                        .collect()
                }
                Op::Add(a, b) => v[*a].iter().zip(&v[*b]).map(|(a, b)| a + b).collect(),
                Op::Mul(a, b) => v[*a].iter().zip(v[*b].iter().cycle()).map(|(a, b)| a * b).collect(),
                Op::GlobalAvgPool(x) => {
                    let [h, w, c] = self.nodes[*x].hwc;
                    let x = &v[*x];
                    (0..c).map(|ch| (0..h * w).map(|p| x[p * c + ch]).sum::<f32>() / (h * w) as f32).collect()
                }
                Op::Act(x, f) => v[*x].iter().map(|&x| f.eval(x)).collect(),
                Op::Concat(a, b) => {
                    let (ca, cb) = (self.nodes[*a].hwc[2], self.nodes[*b].hwc[2]);
                    v[*a]
                        .chunks_exact(ca)
                        .zip(v[*b].chunks_exact(cb))
                        .flat_map(|(x, y)| x.iter().chain(y))
                        .copied()
                        .collect()
                }
            };
            let value = match fake_quant(id) {
                Some(q) => value.into_iter().map(|x| q.dequantize(q.quantize(x))).collect(),
                None => value,
            };
            v.push(value);
        }
        for &(s, value) in &self.state_updates {
            state.values[s] = Some(v[value].clone());
        }
        Ok(v)
    }
}

/// Element `i` of an input normalised by `norm` (as `evpilot_core::blob::InputNorm::apply`).
pub fn normalise(norm: &[(f32, f32, f32)], i: usize, x: f32) -> f32 {
    match norm.len() {
        0 => x,
        n => {
            let (offset, gain, clip) = norm[if n == 1 { 0 } else { i }];
            ((x - offset) * gain).clamp(-clip, clip)
        }
    }
}

fn relu_if(relu: bool, x: f32) -> f32 {
    if relu { x.max(0.0) } else { x }
}

#[allow(clippy::too_many_arguments)]
fn conv(
    x: &[f32],
    [ih, iw, ic]: [usize; 3],
    [oh, ow, oc]: [usize; 3],
    w: &[f32],
    b: &[f32],
    [kh, kw]: [usize; 2],
    [sh, sw]: [usize; 2],
    [ph, pw]: [usize; 2],
    groups: usize,
    relu: bool,
) -> Vec<f32> {
    let (icg, ocg) = (ic / groups, oc / groups);
    let mut out = vec![0.0f32; oh * ow * oc];
    for oy in 0..oh {
        for ox in 0..ow {
            for o in 0..oc {
                let g = o / ocg;
                let mut acc = b[o];
                for ky in 0..kh {
                    let Some(y) = (oy * sh + ky).checked_sub(ph).filter(|&y| y < ih) else { continue };
                    for kx in 0..kw {
                        let Some(xx) = (ox * sw + kx).checked_sub(pw).filter(|&v| v < iw) else { continue };
                        let src = &x[(y * iw + xx) * ic + g * icg..][..icg];
                        let wts = &w[((o * kh + ky) * kw + kx) * icg..][..icg];
                        acc += src.iter().zip(wts).map(|(a, w)| a * w).sum::<f32>();
                    }
                }
                out[(oy * ow + ox) * oc + o] = relu_if(relu, acc);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conv_pool_and_concat_match_hand_computed_values() {
        let mut g = Graph::default();
        let x = g.input(0, [2, 2, 1], vec![]).unwrap();
        // 3×3 all-ones kernel, pad 1: every output is the sum of the whole 2×2 input (+ bias 1).
        let c = g.conv(x, vec![1.0; 9], vec![1.0], [3, 3], [1, 1], [1, 1], 1, false).unwrap();
        let p = g.global_avg_pool(c).unwrap();
        let cat = g.concat(c, c).unwrap();
        g.output = p;
        let v = g.run(&[&[1.0, 2.0, 3.0, -4.0]], &mut g.initial_state()).unwrap();
        assert_eq!(v[c], [3.0; 4]);
        assert_eq!(v[p], [3.0]);
        assert_eq!(g.nodes[cat].hwc, [2, 2, 2]);
        // Stride 2 over 5×5 with pad 1 and a 3×3 kernel: 3×3 outputs.
        let y = g.input(1, [5, 5, 2], vec![]).unwrap();
        let dw = g.conv(y, vec![0.5; 18], vec![0.0, 0.0], [3, 3], [2, 2], [1, 1], 2, true).unwrap();
        assert_eq!(g.nodes[dw].hwc, [3, 3, 2]);
        assert!(g.conv(y, vec![0.5; 17], vec![0.0, 0.0], [3, 3], [2, 2], [1, 1], 2, true).is_err());
    }

    #[test]
    fn state_carries_the_update_to_the_next_step_and_inputs_are_normalised() {
        let mut g = Graph::default();
        let x = g.input(0, [1, 1, 2], vec![(1.0, 2.0, 3.0)]).unwrap();
        let s = g.state([1, 1, 2]);
        let y = g.add(x, s).unwrap();
        g.update_state(s, y).unwrap();
        g.output = y;
        let mut st = g.initial_state();
        assert_eq!(g.run(&[&[2.0, 10.0]], &mut st).unwrap()[y], [2.0, 3.0], "(x − 1) · 2 clipped at 3");
        assert_eq!(g.run(&[&[2.0, 10.0]], &mut st).unwrap()[y], [4.0, 6.0]);
        assert!(g.run(&[&[2.0]], &mut st).is_err());
        assert!(g.update_state(x, y).is_err(), "only state nodes take updates");
    }
}

//! Lowers a calibrated float [`Graph`] to the int8 blob: every node becomes a tensor with its
//! quantisation (fixed, or from the calibrated range; a state's update takes the state's own), every op
//! the matching int8 op (per-output-channel symmetric weights, int32 biases, requantisation tables, LUTs
//! for activations), state updates become copies after the last op, and input normalisations go into
//! the blob's header table.

use evpilot_core::blob::OpCode;
use evpilot_core::kernels::ADD_LEFT_SHIFT;
use evpilot_core::quant::QuantError;
use thiserror::Error;

use crate::blob_writer::{BlobBuilder, BlobWriteError};
use crate::graph::{Graph, Op, Ranges};
use crate::quantize::{self, ActQuant};

/// A graph that cannot become a blob.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum LowerError {
    /// A requantisation multiplier outside the core's range.
    #[error("node {node}: requantisation multiplier {why:?}")]
    Requant {
        /// Node being lowered.
        node: usize,
        /// Why it does not fit.
        why: QuantError,
    },
    /// A dimension that does not fit the blob's 16-bit fields.
    #[error("node {node}: dimension {dim} exceeds 65535")]
    Dimension {
        /// Node being lowered.
        node: usize,
        /// The dimension.
        dim: usize,
    },
    /// The blob writer refused the result.
    #[error(transparent)]
    Write(#[from] BlobWriteError),
}

fn u16_of(node: usize, dim: usize) -> Result<u16, LowerError> {
    u16::try_from(dim).map_err(|_| LowerError::Dimension { node, dim })
}

/// The quantisation of every node of `graph` under `ranges` (a state update's value takes its state's).
pub fn node_quants(graph: &Graph, ranges: &Ranges) -> Vec<ActQuant> {
    let mut q: Vec<ActQuant> = (0..graph.nodes.len()).map(|id| ranges.quant(graph, id)).collect();
    for &(state, value) in &graph.state_updates {
        q[value] = q[state];
    }
    q
}

/// Writes the blob of `graph` calibrated by `ranges`, for the float model with hash `model_hash`.
pub fn lower(graph: &Graph, ranges: &Ranges, model_hash: u64) -> Result<Vec<u8>, LowerError> {
    let q = node_quants(graph, ranges);
    let mut b = BlobBuilder::new(model_hash);
    let mut tensor = Vec::with_capacity(graph.nodes.len());
    let mut inputs = Vec::new();
    for (id, node) in graph.nodes.iter().enumerate() {
        let hwc = [u16_of(id, node.hwc[0])?, u16_of(id, node.hwc[1])?, u16_of(id, node.hwc[2])?];
        let t = match node.op {
            Op::State => b.state(hwc, q[id].scale, q[id].zero_point),
            _ => b.activation(hwc, q[id].scale, q[id].zero_point),
        };
        tensor.push(t);
        let rq = |m: f64| quantize::requant(m).map_err(|why| LowerError::Requant { node: id, why });
        let pre = f64::from(1u32 << ADD_LEFT_SHIFT);
        let s = |k: usize| f64::from(q[k].scale);
        let full = (-128i8, 127i8);
        match &node.op {
            Op::Input { index, norm } => {
                inputs.push((*index, t));
                if !norm.is_empty() {
                    b.normalise_input(t, norm);
                }
            }
            Op::State => {}
            Op::Conv { x, w, b: bias, kernel, stride, pad, groups, relu } => {
                let oc = bias.len();
                let (wq, ws) = quantize::quantize_weights_per_channel(w, oc);
                let table = quantize::requant_table(q[*x].scale, &ws, q[id].scale)
                    .map_err(|why| LowerError::Requant { node: id, why })?;
                let ic = node_channels(graph, *x) / groups;
                // Input-major weights for the core's register-blocked kernels: plain pointwise
                // convolutions `[in][out]` (layout 1), other one-group ones `[kh][kw][in][out]`
                // (layout 2, when the core gathers their patches); grouped ones `[out][kh][kw][in]`.
                let pointwise = *kernel == [1, 1] && *stride == [1, 1] && *pad == [0, 0] && *groups == 1;
                let patch = kernel[0] * kernel[1] * ic;
                let layout = if pointwise {
                    1
                } else if *groups == 1 && patch <= evpilot_core::kernels::MAX_PATCH {
                    2
                } else {
                    0
                };
                let (dims, wq) = match layout {
                    0 => ([oc, kernel[0], kernel[1], ic], wq),
                    _ => {
                        let transposed = (0..patch * oc).map(|k| wq[(k % oc) * patch + k / oc]).collect();
                        if layout == 1 {
                            ([ic, 1, 1, oc], transposed)
                        } else {
                            ([kernel[0], kernel[1], ic, oc], transposed)
                        }
                    }
                };
                let dims: Vec<u16> = dims.iter().map(|&d| u16_of(id, d)).collect::<Result<_, _>>()?;
                let tw = b.weights(&dims, &wq);
                let tb = b.bias(&quantize::quantize_bias(bias, q[*x].scale, &ws));
                let tq = b.requant(&table);
                let p = [kernel[0], kernel[1], stride[0], stride[1], pad[0], pad[1], *groups, layout];
                let params = p.map(|v| u16::try_from(v).unwrap_or(u16::MAX));
                b.op(OpCode::Conv2d, clamp(*relu, q[id]), &[tensor[*x], tw, tb, tq], t, params);
            }
            Op::Fc { x, w, b: bias, relu } => {
                let oc = bias.len();
                let (wq, ws) = quantize::quantize_weights_per_channel(w, oc);
                let table = quantize::requant_table(q[*x].scale, &ws, q[id].scale)
                    .map_err(|why| LowerError::Requant { node: id, why })?;
                let tw = b.weights(&[u16_of(id, oc)?, u16_of(id, w.len() / oc)?], &wq);
                let tb = b.bias(&quantize::quantize_bias(bias, q[*x].scale, &ws));
                let tq = b.requant(&table);
                b.op(OpCode::FullyConnected, clamp(*relu, q[id]), &[tensor[*x], tw, tb, tq], t, [0; 8]);
            }
            Op::Add(a, c) | Op::Concat(a, c) => {
                let tq = b.requant(&[rq(s(*a) / s(id) / pre)?, rq(s(*c) / s(id) / pre)?]);
                let code = if matches!(node.op, Op::Add(..)) { OpCode::Add } else { OpCode::Concat };
                b.op(code, full, &[tensor[*a], tensor[*c], tq], t, [0; 8]);
            }
            Op::Mul(a, c) => {
                let tq = b.requant(&[rq(s(*a) * s(*c) / s(id))?]);
                b.op(OpCode::Mul, full, &[tensor[*a], tensor[*c], tq], t, [0; 8]);
            }
            Op::GlobalAvgPool(x) => {
                let [h, w, _] = graph.nodes[*x].hwc;
                let tq = b.requant(&[rq(s(*x) / (s(id) * (h * w) as f64))?]);
                b.op(OpCode::GlobalAvgPool, full, &[tensor[*x], tq], t, [0; 8]);
            }
            Op::Act(x, f) => {
                let tl = b.lut(&quantize::activation_lut(*f, q[*x], q[id]));
                b.op(OpCode::Lut, full, &[tensor[*x], tl], t, [0; 8]);
            }
        }
    }
    for &(state, value) in &graph.state_updates {
        b.op(OpCode::Copy, (-128, 127), &[tensor[value]], tensor[state], [0; 8]);
    }
    inputs.sort_unstable();
    let ids: Vec<u32> = inputs.iter().map(|&(_, t)| t).collect();
    Ok(b.finish(&ids, tensor[graph.output])?)
}

fn node_channels(graph: &Graph, id: usize) -> usize {
    graph.nodes[id].hwc[2]
}

/// The output clamp of a conv or FC: a fused ReLU clamps at the output's real zero.
fn clamp(relu: bool, q: ActQuant) -> (i8, i8) {
    if relu { (q.zero_point.clamp(-128, 127) as i8, 127) } else { (-128, 127) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quantize::Activation;
    use evpilot_core::blob::Blob;

    /// A small recurrent conv net with every op kind: conv + SiLU, depthwise conv, squeeze-excite, a
    /// residual add, a gated state update and an FC head with tanh.
    fn net() -> Graph {
        let mut s = 7u64;
        let mut r = |n: usize, a: f32| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * a
                })
                .collect()
        };
        let mut g = Graph::default();
        let x = g.input(0, [6, 8, 2], vec![(0.0, 0.25, 1.0)]).unwrap();
        let c1 = g.conv(x, r(4 * 9 * 2, 0.5), r(4, 0.1), [3, 3], [2, 2], [1, 1], 1, false).unwrap();
        let a1 = g.act(c1, Activation::Silu).unwrap();
        let dw = g.conv(a1, r(4 * 9, 0.5), r(4, 0.1), [3, 3], [1, 1], [1, 1], 4, false).unwrap();
        let pool = g.global_avg_pool(dw).unwrap();
        let se = g.fc(pool, r(16, 0.8), r(4, 0.1), false).unwrap();
        let gate = g.act(se, Activation::Sigmoid).unwrap();
        let scaled = g.mul(dw, gate).unwrap();
        let res = g.add(scaled, a1).unwrap();
        let h = g.state([3, 4, 4]);
        g.fix_quant(h, ActQuant { scale: 1.0 / 128.0, zero_point: 0 });
        let xh = g.concat(res, h).unwrap();
        let zc = g.conv(xh, r(4 * 9 * 8, 0.3), r(4, 0.1), [3, 3], [1, 1], [1, 1], 1, false).unwrap();
        let z = g.act(zc, Activation::Sigmoid).unwrap();
        let one_minus = g.act(z, Activation::OneMinus).unwrap();
        let cc = g.conv(xh, r(4 * 9 * 8, 0.3), r(4, 0.1), [3, 3], [1, 1], [1, 1], 1, false).unwrap();
        let cand = g.act(cc, Activation::Tanh).unwrap();
        let keep = g.mul(one_minus, h).unwrap();
        let new = g.mul(z, cand).unwrap();
        let h_next = g.add(keep, new).unwrap();
        g.update_state(h, h_next).unwrap();
        let pooled = g.global_avg_pool(h_next).unwrap();
        let v = g.input(1, [1, 1, 3], vec![(0.5, 2.0, 10.0), (0.0, 1.0, 10.0), (-1.0, 0.5, 10.0)]).unwrap();
        let vf = g.fc(v, r(15, 0.7), r(5, 0.1), true).unwrap();
        let cat = g.concat(pooled, vf).unwrap();
        let hid = g.fc(cat, r(9 * 8, 0.6), r(8, 0.1), true).unwrap();
        let out = g.fc(hid, r(32, 0.6), r(4, 0.1), false).unwrap();
        g.output = g.act(out, Activation::Tanh).unwrap();
        g
    }

    fn inputs(t: usize) -> (Vec<f32>, Vec<f32>) {
        let events = (0..96).map(|i| ((i * 7 + t * 3) % 6) as f32).collect();
        (events, vec![0.2 * t as f32, -0.3, 1.5])
    }

    /// The float graph and the int8 blob, step by step over one sequence, both from a reset state.
    fn outputs(g: &Graph, bytes: &[u8], steps: std::ops::Range<usize>) -> Vec<([f32; 4], [f32; 4])> {
        let blob = Blob::parse(bytes).unwrap();
        let mut arena = vec![0i8; blob.arena_len];
        blob.reset_state(&mut arena);
        let mut st = g.initial_state();
        let q =
            |t: &evpilot_core::blob::Tensor, x: f32| ActQuant { scale: t.scale, zero_point: t.zero_point }.quantize(x);
        steps
            .map(|t| {
                let (e, v) = inputs(t);
                let float = g.run(&[&e, &v], &mut st).unwrap()[g.output].clone();
                let ins: Vec<Vec<i8>> = [&e, &v]
                    .iter()
                    .enumerate()
                    .map(|(k, x)| {
                        let tk = blob.tensor(blob.inputs[k]).unwrap();
                        let norm = blob.input_norm(k);
                        x.iter().enumerate().map(|(i, &x)| q(&tk, norm.apply(i, x))).collect()
                    })
                    .collect();
                let mut out = [0i8; 4];
                blob.run(&mut arena, &[&ins[0], &ins[1]], &mut out).unwrap();
                (float.try_into().unwrap(), out.map(|v| f32::from(v) / 128.0))
            })
            .collect()
    }

    #[test]
    fn the_lowered_blob_follows_the_float_graph_over_a_sequence() {
        let g = net();
        let mut ranges = Ranges::new(&g);
        let mut st = g.initial_state();
        for t in 0..12 {
            let (e, v) = inputs(t);
            ranges.observe(&g.run(&[&e, &v], &mut st).unwrap());
        }
        let bytes = lower(&g, &ranges, 42).unwrap();
        let blob = Blob::parse(&bytes).unwrap();
        assert_eq!(blob.model_hash, 42);
        let mut worst = 0.0f32;
        for (t, (float, fixed)) in outputs(&g, &bytes, 0..12).into_iter().enumerate() {
            for (a, b) in float.iter().zip(&fixed) {
                worst = worst.max((a - b).abs());
            }
            assert!(float.iter().any(|v| v.abs() > 0.05), "step {t}: a degenerate net hides errors: {float:?}");
        }
        // Eleven int8 layers, one recurrent, each rounding by half an output LSB: within 4 LSB of the
        // tanh output (1/128). Measured: 0.0082.
        assert!(worst < 4.0 / 128.0, "worst |float − fixed| {worst}");
        // The state matters: step 6 after steps 0–5 differs from step 6 from a reset state.
        let (carried, fresh) = (outputs(&g, &bytes, 0..7)[6], outputs(&g, &bytes, 6..7)[0]);
        assert_ne!(carried.0, fresh.0, "float");
        assert_ne!(carried.1, fresh.1, "fixed");
    }

    #[test]
    fn a_state_update_takes_the_state_quantisation() {
        let g = net();
        let ranges = Ranges::new(&g);
        let q = node_quants(&g, &ranges);
        let (s, v) = g.state_updates[0];
        assert_eq!(q[s], q[v]);
    }
}

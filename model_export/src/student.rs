//! The deployed student as a float [`Graph`]: the event encoder F_S (stem, MBConv blocks with
//! squeeze-excite and residuals, ConvGRUs with their hidden state, global average pool, projection
//! MLP) and the shared action decoder A, read from the trainer's `student.safetensors` (tensor names
//! and layouts in `docs/formats.md`) with every BatchNorm folded into its convolution.
//!
//! The graph's inputs are the deployed step's (`evpilot_core::policy`): the HWC event counts,
//! normalised to `min(c, clip) / clip`, and the vector `[command ×3, previous action ×4, state …]`,
//! normalised as the trainer normalises the observation. The decoder's three vector layers become one
//! block-diagonal fully connected layer over that vector.

use std::collections::BTreeMap;

use safetensors::{Dtype, SafeTensors};
use thiserror::Error;

use crate::graph::{Graph, GraphError, NodeId, Ranges};
use crate::quantize::{ActQuant, Activation, fold_batchnorm};
use crate::split::{ChannelSplit, Expanded};

/// A student that cannot be read or built.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum StudentError {
    /// The file is not a readable safetensors file.
    #[error("not a safetensors file: {0}")]
    Format(String),
    /// A tensor the architecture needs is absent.
    #[error("tensor `{0}` is missing")]
    Missing(String),
    /// A tensor of the wrong dtype or shape.
    #[error("tensor `{name}`: shape {got:?}, expected {expected}")]
    Shape {
        /// Tensor name.
        name: String,
        /// Its shape.
        got: Vec<usize>,
        /// What was expected.
        expected: String,
    },
    /// The architecture does not fit together.
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// A block's channel groups are not a partition of its expanded channels, or the layers after
    /// them do not take that many channels.
    #[error("`{0}`: the channel groups do not cover each expanded channel once, or do not fit this layer")]
    Split(String),
}

/// The float tensors of a safetensors file (F32 as is, F64 narrowed).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Weights {
    tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

impl Weights {
    /// Reads every F32 and F64 tensor of the safetensors `bytes`.
    pub fn from_safetensors(bytes: &[u8]) -> Result<Self, StudentError> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| StudentError::Format(format!("{e:?}")))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let data: Vec<f32> = match view.dtype() {
                Dtype::F32 => {
                    view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
                }
                Dtype::F64 => view
                    .data()
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(core::array::from_fn(|k| b[k])) as f32)
                    .collect(),
                _ => continue,
            };
            tensors.insert(name, (view.shape().to_vec(), data));
        }
        Ok(Self { tensors })
    }

    /// Tensor `name` with its shape.
    pub fn get(&self, name: &str) -> Result<(&[usize], &[f32]), StudentError> {
        self.tensors
            .get(name)
            .map(|(s, d)| (s.as_slice(), d.as_slice()))
            .ok_or_else(|| StudentError::Missing(name.into()))
    }

    /// Tensor `name`, which must have `rank` dimensions; returns the shape and data.
    fn ranked(&self, name: &str, rank: usize) -> Result<(&[usize], &[f32]), StudentError> {
        let (shape, data) = self.get(name)?;
        if shape.len() != rank {
            return Err(StudentError::Shape {
                name: name.into(),
                got: shape.to_vec(),
                expected: format!("rank {rank}"),
            });
        }
        Ok((shape, data))
    }

    /// Whether tensor `name` exists.
    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// One MBConv block of the encoder (the trainer's `StudentConfig` says which; shapes come from the
/// weights).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BlockArch {
    /// Variable prefix under `encoder.` (`s{stage}b{k}`).
    pub name: String,
    /// Depthwise kernel size.
    pub kernel: usize,
    /// Depthwise stride.
    pub stride: usize,
    /// Whether the block has a 1×1 expansion (expansion factor ≠ 1).
    pub expand: bool,
    /// Squeeze-and-excitation.
    pub squeeze_excite: bool,
    /// Residual connection (stride 1, same channels).
    pub residual: bool,
    /// The ConvGRU that follows this block (variable prefix under `encoder.`, e.g. `gru3`).
    pub gru: Option<String>,
}

/// Everything about the student that its weights do not say.
#[derive(Clone, Debug, PartialEq)]
pub struct StudentArch {
    /// Event stack height, width, channels.
    pub events_hwc: [usize; 3],
    /// Event counts are clipped at this and divided by it.
    pub event_clip: u16,
    /// The encoder's MBConv blocks in order.
    pub blocks: Vec<BlockArch>,
    /// Normalisation `(offset, gain, clip)` of each vector value: command ×3, previous action ×4, then
    /// the decoder's state inputs.
    pub vector_norm: Vec<(f32, f32, f32)>,
    /// BatchNorm epsilon.
    pub bn_eps: f32,
}

/// `[out, in/groups, kh, kw]` (PyTorch) → `[out][kh][kw][in/groups]` (the core's HWC layout).
fn ohwi(shape: &[usize], w: &[f32]) -> Vec<f32> {
    let [o, i, kh, kw] = [shape[0], shape[1], shape[2], shape[3]];
    let mut out = vec![0.0; w.len()];
    for oc in 0..o {
        for ic in 0..i {
            for y in 0..kh {
                for x in 0..kw {
                    out[((oc * kh + y) * kw + x) * i + ic] = w[((oc * i + ic) * kh + y) * kw + x];
                }
            }
        }
    }
    out
}

struct Builder<'a> {
    g: Graph,
    w: &'a Weights,
    eps: f32,
    split: &'a ChannelSplit,
    expanded: Vec<Expanded>,
}

/// Rows `rows` of `w`, a row-major matrix of `n_rows` rows.
fn take_rows(w: &[f32], n_rows: usize, rows: &[usize]) -> Vec<f32> {
    let len = w.len() / n_rows.max(1);
    rows.iter().flat_map(|&r| &w[r * len..(r + 1) * len]).copied().collect()
}

/// `v` reordered so that element `k` is `v[order[k]]`; as is when `order` is empty.
fn reordered(v: &[f32], order: &[usize]) -> Vec<f32> {
    if order.is_empty() { v.to_vec() } else { order.iter().map(|&k| v[k]).collect() }
}

/// A convolution with its BatchNorm folded in.
struct Folded {
    /// PyTorch shape `[out, in / groups, kh, kw]`.
    shape: Vec<usize>,
    /// HWC weights `[out][kh][kw][in / groups]`.
    w: Vec<f32>,
    /// Bias per output channel.
    b: Vec<f32>,
}

impl Builder<'_> {
    /// Conv (no bias) + BatchNorm under `prefix` (`.conv.weight`, `.bn.*`), folded.
    fn folded(&self, prefix: &str) -> Result<Folded, StudentError> {
        let (shape, w) = self.w.ranked(&format!("{prefix}.conv.weight"), 4)?;
        let (shape, mut w) = (shape.to_vec(), ohwi(shape, w));
        let bn = |k: &str| self.w.get(&format!("{prefix}.bn.{k}")).map(|(_, d)| d.to_vec());
        let (gamma, beta, mean, var) = (bn("weight")?, bn("bias")?, bn("running_mean")?, bn("running_var")?);
        let mut b = vec![0.0; shape[0]];
        if [&gamma, &beta, &mean, &var].iter().any(|v| v.len() != shape[0]) {
            return Err(StudentError::Shape {
                name: format!("{prefix}.bn"),
                got: vec![gamma.len()],
                expected: format!("[{}]", shape[0]),
            });
        }
        fold_batchnorm(&mut w, &mut b, &gamma, &beta, &mean, &var, self.eps);
        Ok(Folded { shape, w, b })
    }

    /// Conv + BatchNorm under `prefix`, folded, its input channels taken in `inputs` order (see
    /// [`reordered`]; one group only when reordered).
    fn conv_bn(
        &mut self,
        x: NodeId,
        prefix: &str,
        stride: usize,
        groups: usize,
        inputs: &[usize],
    ) -> Result<NodeId, StudentError> {
        let Folded { shape, w, b } = self.folded(prefix)?;
        if !inputs.is_empty() && (inputs.len() != shape[1] || groups != 1) {
            return Err(StudentError::Split(prefix.into()));
        }
        let w = if inputs.is_empty() { w } else { w.chunks(shape[1]).flat_map(|row| reordered(row, inputs)).collect() };
        let (k, pad) = ([shape[2], shape[3]], [shape[2] / 2, shape[3] / 2]);
        Ok(self.g.conv(x, w, b, k, [stride; 2], pad, groups, false)?)
    }

    /// A biased convolution (`.weight`, `.bias`), symmetric padding `k / 2`.
    fn conv(&mut self, x: NodeId, prefix: &str) -> Result<NodeId, StudentError> {
        let (shape, w) = self.w.ranked(&format!("{prefix}.weight"), 4)?;
        let (shape, w) = (shape.to_vec(), ohwi(shape, w));
        let b = self.w.get(&format!("{prefix}.bias"))?.1.to_vec();
        Ok(self.g.conv(x, w, b, [shape[2], shape[3]], [1, 1], [shape[2] / 2, shape[3] / 2], 1, false)?)
    }

    /// A linear layer (`.weight [out, in]`, `.bias`) on a `[1, 1, in]` node; a 1×1 conv's weights work
    /// too. Its inputs are taken in `inputs` order and its outputs given in `outputs` order (see
    /// [`reordered`]).
    fn linear(
        &mut self,
        x: NodeId,
        prefix: &str,
        relu: bool,
        (inputs, outputs): (&[usize], &[usize]),
    ) -> Result<NodeId, StudentError> {
        let w = self.w.get(&format!("{prefix}.weight"))?.1;
        let b = self.w.get(&format!("{prefix}.bias"))?.1;
        let n_in = w.len() / b.len().max(1);
        if (!inputs.is_empty() && inputs.len() != n_in) || (!outputs.is_empty() && outputs.len() != b.len()) {
            return Err(StudentError::Split(prefix.into()));
        }
        let w: Vec<f32> = w.chunks(n_in.max(1)).flat_map(|row| reordered(row, inputs)).collect();
        let w = if outputs.is_empty() { w } else { take_rows(&w, b.len(), outputs) };
        Ok(self.g.fc(x, w, reordered(b, outputs), relu)?)
    }

    fn silu(&mut self, x: NodeId) -> Result<NodeId, StudentError> {
        Ok(self.g.act(x, Activation::Silu)?)
    }

    /// The expansion, SiLU and depthwise convolution of block `p` on `x`, once per channel group of
    /// `groups`, the depthwise outputs concatenated (channels in the groups' order).
    fn split_expansion(
        &mut self,
        x: NodeId,
        p: &str,
        stride: usize,
        groups: &[Vec<usize>],
    ) -> Result<NodeId, StudentError> {
        let Folded { shape: eshape, w: ew, b: eb } = self.folded(&format!("{p}.expand"))?;
        let Folded { shape: dshape, w: dw, b: db } = self.folded(&format!("{p}.depthwise"))?;
        let mut all = groups.concat();
        all.sort_unstable();
        if !all.iter().copied().eq(0..eb.len()) || db.len() != eb.len() {
            return Err(StudentError::Split(p.into()));
        }
        let mut out: Option<NodeId> = None;
        for g in groups {
            let pick = |v: &[f32]| reordered(v, g);
            let (k, pad) = ([eshape[2], eshape[3]], [eshape[2] / 2, eshape[3] / 2]);
            let e = self.g.conv(x, take_rows(&ew, eb.len(), g), pick(&eb), k, [1, 1], pad, 1, false)?;
            let s = self.silu(e)?;
            let (k, pad) = ([dshape[2], dshape[3]], [dshape[2] / 2, dshape[3] / 2]);
            let d = self.g.conv(s, take_rows(&dw, db.len(), g), pick(&db), k, [stride; 2], pad, g.len(), false)?;
            out = Some(match out {
                Some(o) => self.g.concat(o, d)?,
                None => d,
            });
        }
        out.ok_or_else(|| StudentError::Split(p.into()))
    }

    fn mbconv(&mut self, x: NodeId, blk: &BlockArch) -> Result<NodeId, StudentError> {
        let p = format!("encoder.{}", blk.name);
        let groups = self.split.groups(&blk.name).filter(|_| blk.expand);
        // The depthwise output's channels: the groups' order (absorbed below), or as trained.
        let order = groups.map(<[Vec<usize>]>::concat).unwrap_or_default();
        let d = match groups {
            Some(groups) => self.split_expansion(x, &p, blk.stride, groups)?,
            None => {
                let mut h = x;
                if blk.expand {
                    let e = self.conv_bn(h, &format!("{p}.expand"), 1, 1, &[])?;
                    h = self.silu(e)?;
                    self.expanded.push(Expanded { block: blk.name.clone(), pre: e, post: h });
                }
                let mid = self.g.nodes[h].hwc[2];
                self.conv_bn(h, &format!("{p}.depthwise"), blk.stride, mid, &[])?
            }
        };
        let mut h = self.silu(d)?;
        if blk.squeeze_excite {
            let pooled = self.g.global_avg_pool(h)?;
            let r = self.linear(pooled, &format!("{p}.se_reduce"), false, (&order, &[]))?;
            let r = self.silu(r)?;
            let e = self.linear(r, &format!("{p}.se_expand"), false, (&[], &order))?;
            let gate = self.g.act(e, Activation::Sigmoid)?;
            h = self.g.mul(h, gate)?;
        }
        let out = self.conv_bn(h, &format!("{p}.project"), 1, 1, &order)?;
        Ok(if blk.residual { self.g.add(out, x)? } else { out })
    }

    /// ConvGRU `prefix` on `x` with its hidden state: `z, r = σ(W [x, h])`, `h̃ = tanh(U [x, r h])`,
    /// `h' = (1 − z) h + z h̃`. The gate convolution is split into its z and r halves.
    fn conv_gru(&mut self, x: NodeId, prefix: &str) -> Result<NodeId, StudentError> {
        let hwc = self.g.nodes[x].hwc;
        let c = hwc[2];
        let h = self.g.state(hwc);
        // h stays in (−1, 1): a convex combination of its start (0) and tanh outputs.
        self.g.fix_quant(h, ActQuant { scale: 1.0 / 128.0, zero_point: 0 });
        let xh = self.g.concat(x, h)?;
        let name = format!("{prefix}.gates.weight");
        let (shape, w) = self.w.ranked(&name, 4)?;
        if shape[..2] != [2 * c, 2 * c] {
            return Err(StudentError::Shape {
                name,
                got: shape.to_vec(),
                expected: format!("[{}, {}, k, k]", 2 * c, 2 * c),
            });
        }
        let (shape, w) = (shape.to_vec(), ohwi(shape, w));
        let b = self.w.get(&format!("{prefix}.gates.bias"))?.1.to_vec();
        let (k, pad) = ([shape[2], shape[3]], [shape[2] / 2, shape[3] / 2]);
        let half = w.len() / 2;
        let zc = self.g.conv(xh, w[..half].to_vec(), b[..c].to_vec(), k, [1, 1], pad, 1, false)?;
        let rc = self.g.conv(xh, w[half..].to_vec(), b[c..].to_vec(), k, [1, 1], pad, 1, false)?;
        let z = self.g.act(zc, Activation::Sigmoid)?;
        let r = self.g.act(rc, Activation::Sigmoid)?;
        let rh = self.g.mul(r, h)?;
        let xrh = self.g.concat(x, rh)?;
        let cand = self.conv(xrh, &format!("{prefix}.candidate"))?;
        let cand = self.g.act(cand, Activation::Tanh)?;
        let one_minus_z = self.g.act(z, Activation::OneMinus)?;
        let keep = self.g.mul(one_minus_z, h)?;
        let new = self.g.mul(z, cand)?;
        let next = self.g.add(keep, new)?;
        self.g.update_state(h, next)?;
        Ok(next)
    }

    /// The decoder's command, previous-action and (optional) state layers as one block-diagonal layer
    /// over the vector input, ReLU.
    fn vector_layers(&mut self, v: NodeId) -> Result<NodeId, StudentError> {
        let n_in = self.g.nodes[v].len();
        let mut parts = vec![("decoder.command", 0, 3), ("decoder.prev_action", 3, 4)];
        if self.w.has("decoder.state.weight") {
            parts.push(("decoder.state", 7, n_in.saturating_sub(7)));
        }
        let (mut w, mut b) = (Vec::new(), Vec::new());
        for (name, start, len) in parts {
            let (shape, pw) = self.w.ranked(&format!("{name}.weight"), 2)?;
            if shape[1] != len || start + len > n_in {
                return Err(StudentError::Shape {
                    name: format!("{name}.weight"),
                    got: shape.to_vec(),
                    expected: format!("[_, {len}] over vector values {start}..{}", start + len),
                });
            }
            for row in pw.chunks_exact(len) {
                w.extend((0..n_in).map(|j| if (start..start + len).contains(&j) { row[j - start] } else { 0.0 }));
            }
            b.extend_from_slice(self.w.get(&format!("{name}.bias"))?.1);
        }
        Ok(self.g.fc(v, w, b, true)?)
    }
}

/// The deployed student's graph, and the blocks whose expanded tensors are one group in it.
#[derive(Clone, Debug, PartialEq)]
pub struct StudentGraph {
    /// The float network.
    pub graph: Graph,
    /// Blocks with an expansion built as one group.
    pub expanded: Vec<Expanded>,
}

/// The deployed student (see the module docs) from its weights and architecture, the expanded
/// tensors of the blocks `split` names built per channel group (the same function).
pub fn student_graph(
    weights: &Weights,
    arch: &StudentArch,
    split: &ChannelSplit,
) -> Result<StudentGraph, StudentError> {
    let mut s = Builder { g: Graph::default(), w: weights, eps: arch.bn_eps, split, expanded: Vec::new() };
    let clip = f32::from(arch.event_clip.max(1));
    let x = s.g.input(0, arch.events_hwc, vec![(0.0, 1.0 / clip, 1.0)])?;
    // Counts 0..=clip land on exact int8 steps: c / clip · (clip · k) − 128 with k = ⌊255 / clip⌋.
    let steps = clip * (255.0 / clip).floor().max(1.0);
    s.g.fix_quant(x, ActQuant { scale: 1.0 / steps, zero_point: -128 });
    let stem = s.conv_bn(x, "encoder.stem", 2, 1, &[])?;
    let mut h = s.silu(stem)?;
    for blk in &arch.blocks {
        h = s.mbconv(h, blk)?;
        if let Some(gru) = &blk.gru {
            h = s.conv_gru(h, &format!("encoder.{gru}"))?;
        }
    }
    let as_is: (&[usize], &[usize]) = (&[], &[]);
    let pooled = s.g.global_avg_pool(h)?;
    let p1 = s.linear(pooled, "encoder.proj1", true, as_is)?;
    let features = s.linear(p1, "encoder.proj2", false, as_is)?;
    let v = s.g.input(1, [1, 1, arch.vector_norm.len()], arch.vector_norm.clone())?;
    let vf = s.vector_layers(v)?;
    let fused_in = s.g.concat(features, vf)?;
    let fused = s.linear(fused_in, "decoder.fusion", true, as_is)?;
    let hidden = s.linear(fused, "decoder.head1", true, as_is)?;
    let head = s.linear(hidden, "decoder.head2", false, as_is)?;
    s.g.output = s.g.act(head, Activation::Tanh)?;
    Ok(StudentGraph { graph: s.g, expanded: s.expanded })
}

/// The student's graph for the blob and its calibrated ranges: built as trained and calibrated by
/// `calibrate`, then, if those ranges call for channel groups ([`ChannelSplit`]), rebuilt with them
/// and calibrated again.
pub fn calibrated_student_graph<E: From<StudentError>>(
    weights: &Weights,
    arch: &StudentArch,
    mut calibrate: impl FnMut(&Graph) -> Result<Ranges, E>,
) -> Result<(Graph, Ranges, ChannelSplit), E> {
    let plain = student_graph(weights, arch, &ChannelSplit::default())?;
    let ranges = calibrate(&plain.graph)?;
    let split = ChannelSplit::from_ranges(&plain.expanded, &ranges);
    if split == ChannelSplit::default() {
        return Ok((plain.graph, ranges, split));
    }
    let graph = student_graph(weights, arch, &split)?.graph;
    let ranges = calibrate(&graph)?;
    Ok((graph, ranges, split))
}

/// FNV-1a 64 of `bytes`: the model hash a blob records for the checkpoint it came from.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pytorch_weights_become_hwc_kernels() {
        // w[o][i][y][x] = 1000 o + 100 i + 10 y + x for a 2×3×2×2 kernel.
        let shape = [2, 3, 2, 2];
        let w: Vec<f32> =
            (0..24).map(|k| (1000 * (k / 12) + 100 * (k / 4 % 3) + 10 * (k / 2 % 2) + k % 2) as f32).collect();
        let t = ohwi(&shape, &w);
        // t[o][y][x][i] at index ((o·kh + y)·kw + x)·in + i.
        let at = |o: usize, y: usize, x: usize, i: usize| t[((o * 2 + y) * 2 + x) * 3 + i];
        assert_eq!(at(1, 0, 1, 2), 1201.0);
        assert_eq!(at(0, 1, 0, 1), 110.0);
    }

    #[test]
    fn fnv1a_matches_the_published_vectors() {
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn missing_and_misshapen_tensors_are_named() {
        let arch = StudentArch {
            events_hwc: [8, 8, 2],
            event_clip: 8,
            blocks: vec![],
            vector_norm: vec![(0.0, 1.0, 10.0); 7],
            bn_eps: 1e-5,
        };
        let err = student_graph(&Weights::default(), &arch, &ChannelSplit::default()).unwrap_err();
        assert_eq!(err, StudentError::Missing("encoder.stem.conv.weight".into()));
        assert!(matches!(Weights::from_safetensors(b"garbage"), Err(StudentError::Format(_))));
    }
}

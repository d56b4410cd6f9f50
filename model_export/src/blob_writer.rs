//! Writes the blob format of `evpilot_core::blob` (see `docs/formats.md`): tensors, ops, constants and
//! the static memory plan, with the header and CRC-32 filled in by [`BlobBuilder::finish`].
//!
//! The memory plan is computed at finish from the op order: each activation lives from the op that
//! writes it (network inputs: from the start) to the last op that reads it (the output: to the end),
//! recurrent state for the whole run; tensors are placed largest first at the lowest 8-aligned offset
//! that overlaps no tensor alive at the same time (the greedy planner of TFLite Micro).

use evpilot_core::blob::{self, HEADER_LEN, MAGIC, MAX_INPUTS, OP_LEN, OpCode, TENSOR_LEN, VERSION};
use evpilot_core::quant::Requant;
use thiserror::Error;

/// A blob that cannot be written.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum BlobWriteError {
    /// The core's parser rejects the result (a bug in the graph given to the builder).
    #[error("the written blob does not validate: {0:?}")]
    Invalid(blob::BlobError),
    /// A size exceeds the format's 32-bit fields.
    #[error("blob too large: {0}")]
    TooLarge(&'static str),
}

#[derive(Clone, Debug)]
struct TensorRec {
    kind: u8,
    dims: [u16; 4],
    offset: u32,
    len: u32,
    scale: f32,
    zero_point: i32,
}

#[derive(Clone, Debug)]
struct OpRec {
    code: u8,
    act: (i8, i8),
    inputs: [u32; 4],
    output: u32,
    params: [u16; 8],
}

/// Builds a blob: add tensors and ops in execution order, then [`BlobBuilder::finish`].
#[derive(Clone, Debug, Default)]
pub struct BlobBuilder {
    model_hash: u64,
    tensors: Vec<TensorRec>,
    ops: Vec<OpRec>,
    data: Vec<u8>,
    /// `(input tensor id, normalisation tensor id)`.
    norms: Vec<(u32, u32)>,
}

fn align8(n: usize) -> usize {
    n.div_ceil(8) * 8
}

fn dims4(dims: &[u16]) -> [u16; 4] {
    let mut d = [1u16; 4];
    d[..dims.len().min(4)].copy_from_slice(&dims[..dims.len().min(4)]);
    d
}

impl BlobBuilder {
    /// An empty blob for the float model with hash `model_hash`.
    pub fn new(model_hash: u64) -> Self {
        Self { model_hash, ..Self::default() }
    }

    fn push(&mut self, rec: TensorRec) -> u32 {
        self.tensors.push(rec);
        (self.tensors.len() - 1) as u32
    }

    fn constant(&mut self, kind: u8, dims: &[u16], bytes: &[u8]) -> u32 {
        let offset = align8(self.data.len());
        self.data.resize(offset, 0);
        self.data.extend_from_slice(bytes);
        self.push(TensorRec {
            kind,
            dims: dims4(dims),
            offset: offset as u32,
            len: bytes.len() as u32,
            scale: 1.0,
            zero_point: 0,
        })
    }

    /// An int8 activation `[h, w, c]` with its quantisation (placed in the arena at finish).
    pub fn activation(&mut self, hwc: [u16; 3], scale: f32, zero_point: i32) -> u32 {
        self.arena_tensor(0, hwc, scale, zero_point)
    }

    /// Int8 recurrent state `[h, w, c]`: kept in the arena between runs, in a region of its own.
    pub fn state(&mut self, hwc: [u16; 3], scale: f32, zero_point: i32) -> u32 {
        self.arena_tensor(5, hwc, scale, zero_point)
    }

    fn arena_tensor(&mut self, kind: u8, hwc: [u16; 3], scale: f32, zero_point: i32) -> u32 {
        let len = hwc.iter().map(|&d| usize::from(d)).product::<usize>();
        self.push(TensorRec { kind, dims: dims4(&hwc), offset: 0, len: len as u32, scale, zero_point })
    }

    /// Normalises network input `input` by `(offset, gain, clip)` per element (or one triple for every
    /// element): the deployed step feeds `clamp((x − offset) · gain, ±clip)`.
    pub fn normalise_input(&mut self, input: u32, triples: &[(f32, f32, f32)]) {
        let bytes: Vec<u8> = triples.iter().flat_map(|&(o, g, c)| [o, g, c]).flat_map(f32::to_le_bytes).collect();
        let id = self.constant(6, &[triples.len() as u16, 3], &bytes);
        self.norms.push((input, id));
    }

    /// Int8 weights of shape `dims`.
    pub fn weights(&mut self, dims: &[u16], w: &[i8]) -> u32 {
        let bytes: Vec<u8> = w.iter().map(|&v| v as u8).collect();
        self.constant(1, dims, &bytes)
    }

    /// Int32 biases.
    pub fn bias(&mut self, b: &[i32]) -> u32 {
        let bytes: Vec<u8> = b.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.constant(2, &[b.len() as u16], &bytes)
    }

    /// A requantisation table (one entry per output channel).
    pub fn requant(&mut self, table: &[Requant]) -> u32 {
        let bytes: Vec<u8> =
            table.iter().flat_map(|r| r.multiplier.to_le_bytes().into_iter().chain(r.shift.to_le_bytes())).collect();
        self.constant(3, &[table.len() as u16], &bytes)
    }

    /// A 256-entry lookup table.
    pub fn lut(&mut self, lut: &[i8; 256]) -> u32 {
        let bytes: Vec<u8> = lut.iter().map(|&v| v as u8).collect();
        self.constant(4, &[256], &bytes)
    }

    /// An op reading `inputs` (see `OpCode` for their order) and writing `output`.
    pub fn op(&mut self, code: OpCode, act: (i8, i8), inputs: &[u32], output: u32, params: [u16; 8]) {
        let mut ins = [u32::MAX; 4];
        ins[..inputs.len().min(4)].copy_from_slice(&inputs[..inputs.len().min(4)]);
        let code = match code {
            OpCode::Conv2d => 1,
            OpCode::FullyConnected => 2,
            OpCode::Add => 3,
            OpCode::Mul => 4,
            OpCode::GlobalAvgPool => 5,
            OpCode::Lut => 6,
            OpCode::Concat => 7,
            OpCode::Copy => 8,
        };
        self.ops.push(OpRec { code, act, inputs: ins, output, params });
    }

    /// The memory plan: arena offsets of the arena tensors (by tensor id; constants get 0) and the
    /// arena length (see the module docs).
    fn plan(&self, inputs: &[u32], output: u32) -> (Vec<u32>, usize) {
        let end = self.ops.len();
        let mut live: Vec<Option<(usize, usize)>> = vec![None; self.tensors.len()];
        let mut touch = |id: u32, at: usize| {
            if let Some(slot) = live.get_mut(id as usize) {
                *slot = Some(slot.map_or((at, at), |(a, b)| (a.min(at), b.max(at))));
            }
        };
        for &id in inputs {
            touch(id, 0);
        }
        for (k, op) in self.ops.iter().enumerate() {
            op.inputs.iter().chain([&op.output]).for_each(|&id| touch(id, k));
        }
        touch(output, end);
        let mut order: Vec<usize> =
            (0..self.tensors.len()).filter(|&i| matches!(self.tensors[i].kind, 0 | 5)).collect();
        for i in &order {
            if self.tensors[*i].kind == 5 || live[*i].is_none() {
                live[*i] = Some((0, end));
            }
        }
        order.sort_by_key(|&i| (std::cmp::Reverse(self.tensors[i].len), i));
        let mut offsets = vec![0u32; self.tensors.len()];
        let mut placed: Vec<(usize, usize, (usize, usize))> = Vec::new();
        let mut arena_len = 0;
        for i in order {
            let (len, life) = (self.tensors[i].len as usize, live[i].unwrap_or((0, end)));
            // State shares its region with nothing, not even tensors whose lifetimes do not overlap.
            let state = self.tensors[i].kind == 5;
            let mut clashes: Vec<(usize, usize)> = placed
                .iter()
                .filter(|(_, _, l)| state || l.1 == usize::MAX || (l.0 <= life.1 && life.0 <= l.1))
                .map(|&(o, n, _)| (o, o + n))
                .collect();
            clashes.sort_unstable();
            let mut offset = 0;
            for (start, stop) in clashes {
                if offset + len <= start {
                    break;
                }
                offset = offset.max(align8(stop));
            }
            offsets[i] = offset as u32;
            arena_len = arena_len.max(offset + len);
            placed.push((offset, len, if state { (0, usize::MAX) } else { life }));
        }
        (offsets, arena_len)
    }

    /// Writes the blob with `inputs` (1 to 4 tensor ids) and `output` as the network's input and output
    /// tensors, and checks it with the core's own parser.
    pub fn finish(&self, inputs: &[u32], output: u32) -> Result<Vec<u8>, BlobWriteError> {
        if inputs.is_empty() || inputs.len() > MAX_INPUTS {
            return Err(BlobWriteError::TooLarge("inputs (1 to 4)"));
        }
        let (offsets, arena_len) = self.plan(inputs, output);
        let tensors_off = HEADER_LEN;
        let ops_off = align8(tensors_off + self.tensors.len() * TENSOR_LEN);
        let data_off = align8(ops_off + self.ops.len() * OP_LEN);
        let total = data_off + self.data.len();
        let u32_of = |n: usize, what| u32::try_from(n).map_err(|_| BlobWriteError::TooLarge(what));
        let mut b = vec![0u8; total];
        b[..8].copy_from_slice(&MAGIC);
        let put = |b: &mut [u8], at: usize, v: u32| b[at..at + 4].copy_from_slice(&v.to_le_bytes());
        put(&mut b, 8, VERSION);
        put(&mut b, 16, u32_of(total, "total length")?);
        put(&mut b, 20, self.model_hash as u32);
        put(&mut b, 24, (self.model_hash >> 32) as u32);
        put(&mut b, 28, u32_of(arena_len, "arena")?);
        put(&mut b, 32, self.tensors.len() as u32);
        put(&mut b, 36, self.ops.len() as u32);
        put(&mut b, 40, tensors_off as u32);
        put(&mut b, 44, ops_off as u32);
        put(&mut b, 48, data_off as u32);
        put(&mut b, 52, u32_of(self.data.len(), "data")?);
        put(&mut b, 56, inputs.len() as u32);
        put(&mut b, 60, output);
        for k in 0..MAX_INPUTS {
            let input = inputs.get(k).copied();
            put(&mut b, 64 + 4 * k, input.unwrap_or(u32::MAX));
            let norm = self.norms.iter().find(|(i, _)| Some(*i) == input).map(|(_, n)| *n);
            put(&mut b, 80 + 4 * k, norm.unwrap_or(u32::MAX));
        }
        for (i, t) in self.tensors.iter().enumerate() {
            let r = &mut b[tensors_off + i * TENSOR_LEN..][..TENSOR_LEN];
            r[0] = t.kind;
            for (k, d) in t.dims.iter().enumerate() {
                r[4 + 2 * k..6 + 2 * k].copy_from_slice(&d.to_le_bytes());
            }
            put(r, 12, if matches!(t.kind, 0 | 5) { offsets[i] } else { t.offset });
            put(r, 16, t.len);
            put(r, 20, t.scale.to_bits());
            put(r, 24, t.zero_point as u32);
        }
        for (i, op) in self.ops.iter().enumerate() {
            let r = &mut b[ops_off + i * OP_LEN..][..OP_LEN];
            r[0] = op.code;
            r[1] = op.act.0 as u8;
            r[2] = op.act.1 as u8;
            for (k, id) in op.inputs.iter().enumerate() {
                put(r, 4 + 4 * k, *id);
            }
            put(r, 20, op.output);
            for (k, p) in op.params.iter().enumerate() {
                r[24 + 2 * k..26 + 2 * k].copy_from_slice(&p.to_le_bytes());
            }
        }
        b[data_off..].copy_from_slice(&self.data);
        let crc = blob::crc32(&b[16..]);
        put(&mut b, 12, crc);
        blob::Blob::parse(&b).map_err(BlobWriteError::Invalid)?;
        Ok(b)
    }
}

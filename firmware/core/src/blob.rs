//! The weight blob: a versioned, little-endian, CRC-checked file holding a quantised network — tensor
//! table, op list with shapes, constants (weights, biases, requantisation tables, LUTs, input
//! normalisations) and a static memory plan (every activation's offset in one caller-provided arena,
//! recurrent state in regions no other tensor uses) — and the interpreter that runs it with the int8
//! kernels of [`crate::kernels`]. Layout in `docs/formats.md`.
//!
//! [`Blob::parse`] validates everything before anything runs: magic, version, length, CRC-32, every
//! section, tensor and op (kinds, shapes, offsets inside their section or the arena, inputs not
//! overlapping outputs). It returns a typed [`BlobError`] for any malformed input and never panics or
//! reads out of bounds; [`Blob::run`] then only executes.

use core::mem::MaybeUninit;
use core::ops::Range;

use crc::{CRC_32_ISO_HDLC, Crc};

use crate::kernels::{self, Conv2d, FullyConnected, Operand, Pointwise};
use crate::quant::Requant;

/// File magic.
pub const MAGIC: [u8; 8] = *b"EVPBLOB\0";
/// Format version the exporter writes (3: adds conv weight layout 2).
pub const VERSION: u32 = 3;
/// Oldest format version this parser reads (version 2 blobs are version 3 without layout 2).
pub const MIN_VERSION: u32 = 2;
/// Header length, bytes (the fixed header, the input-id table and the input-normalisation table).
pub const HEADER_LEN: usize = 96;
/// Most network inputs (e.g. the event stack and the vector of command, previous action and state).
pub const MAX_INPUTS: usize = 4;
/// Tensor record length, bytes.
pub const TENSOR_LEN: usize = 32;
/// Op record length, bytes.
pub const OP_LEN: usize = 48;
/// Most tensors or ops a blob may declare.
pub const MAX_RECORDS: usize = 4096;
/// Most output channels an op may have (bias and requantisation are staged on the stack).
pub const MAX_CHANNELS: usize = kernels::MAX_OUT_CHANNELS;

static CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);

/// CRC-32 (ISO-HDLC) of `bytes`: the blob checksum over everything after the CRC field.
pub fn crc32(bytes: &[u8]) -> u32 {
    CRC32.checksum(bytes)
}

/// What is wrong with a blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlobError {
    /// Shorter than its header or than `total_len`, or `total_len` does not match.
    Length,
    /// Not an evpilot blob.
    Magic,
    /// A format version this parser does not read.
    Version(u32),
    /// The CRC-32 does not match.
    Crc,
    /// A section lies outside the blob, is misaligned or has the wrong size.
    Section,
    /// Tensor `i` is malformed (kind, shape, offset, length).
    Tensor(u32),
    /// Op `i` is malformed or refers to tensors that do not fit it.
    Op(u32),
    /// The input or output tensor id is invalid.
    Io,
    /// The caller's arena or input/output buffers have the wrong size.
    Buffers,
}

/// Kind of a tensor record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TensorKind {
    /// An int8 activation in the arena.
    Activation,
    /// Int8 constants (weights).
    ConstI8,
    /// Int32 constants (biases).
    ConstI32,
    /// A requantisation table: per channel `i32 multiplier, i32 shift`.
    Requant,
    /// A 256-entry int8 lookup table.
    Lut,
    /// Int8 recurrent state in the arena: kept between runs, reset to its zero point by
    /// [`Blob::reset_state`]; ops read it like an activation.
    State,
    /// An input normalisation: `f32` triples `(offset, gain, clip)`, one per input element or one for
    /// all (`dims [n, 3]`).
    InputNorm,
}

impl TensorKind {
    fn from_u8(b: u8) -> Option<Self> {
        Some(match b {
            0 => Self::Activation,
            1 => Self::ConstI8,
            2 => Self::ConstI32,
            3 => Self::Requant,
            4 => Self::Lut,
            5 => Self::State,
            6 => Self::InputNorm,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn elem_bytes(self) -> usize {
        match self {
            Self::Activation | Self::ConstI8 | Self::Lut | Self::State => 1,
            Self::ConstI32 | Self::InputNorm => 4,
            Self::Requant => 8,
        }
    }
}

/// A parsed tensor record.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tensor {
    /// Kind.
    pub kind: TensorKind,
    /// Shape (unused trailing dims are 1); activations are `[h, w, c, 1]`.
    pub dims: [u16; 4],
    /// Offset in the arena (activations) or the data section (constants), bytes.
    pub offset: u32,
    /// Length, bytes.
    pub len: u32,
    /// Quantisation scale (activations).
    pub scale: f32,
    /// Zero point (activations).
    pub zero_point: i32,
}

impl Tensor {
    /// Number of elements; `usize::MAX` if the product overflows (never a valid tensor).
    fn elems(&self) -> usize {
        self.dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(usize::from(d))).unwrap_or(usize::MAX)
    }

    fn range(&self) -> Range<usize> {
        self.offset as usize..self.offset as usize + self.len as usize
    }

    fn hwc(&self) -> [usize; 3] {
        [usize::from(self.dims[0]), usize::from(self.dims[1]), usize::from(self.dims[2])]
    }

    /// Whether the tensor lives in the arena (an activation or recurrent state).
    pub fn in_arena(&self) -> bool {
        matches!(self.kind, TensorKind::Activation | TensorKind::State)
    }

    fn disjoint(&self, other: &Tensor) -> bool {
        self.range().end <= other.range().start || other.range().end <= self.range().start
    }
}

/// The normalisation of one network input: element `i` of the real input `x` enters the network as
/// `clamp((x − offset_i) · gain_i, −clip_i, clip_i)`, then quantised with the input tensor's scale and
/// zero point.
#[derive(Clone, Copy, Debug)]
pub struct InputNorm<'a> {
    triples: &'a [u8],
}

impl InputNorm<'_> {
    /// `(offset, gain, clip)` of element `i`.
    fn triple(&self, i: usize) -> (f32, f32, f32) {
        let n = self.triples.len() / 12;
        let at = 12 * if n <= 1 { 0 } else { i % n };
        let f = |k: usize| u32_at(self.triples, at + 4 * k).map_or(0.0, f32::from_bits);
        (f(0), f(1), f(2))
    }

    /// The normalised value of `x` at element `i` (the identity when the blob has no normalisation
    /// for this input).
    pub fn apply(&self, i: usize, x: f32) -> f32 {
        if self.triples.is_empty() {
            return x;
        }
        let (offset, gain, clip) = self.triple(i);
        ((x - offset) * gain).clamp(-clip, clip)
    }

    /// The one triple every element shares, if the normalisation has exactly one.
    pub fn shared(&self) -> Option<(f32, f32, f32)> {
        (self.triples.len() == 12).then(|| self.triple(0))
    }
}

/// Op codes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OpCode {
    /// `inputs = [x, weights, bias, requant]`, params `[kh, kw, sh, sw, pad_top, pad_left, groups,
    /// layout]`; weight layout 0 `[out][kh][kw][in / groups]`, 1 `[in][out]` (plain pointwise only),
    /// 2 `[kh][kw][in][out]` (one group, patches of at most [`kernels::MAX_PATCH`] values).
    Conv2d,
    /// `inputs = [x, weights, bias, requant]`.
    FullyConnected,
    /// `inputs = [a, b, requant(a, b; 2 entries, pre-scaled by 2^-20)]`.
    Add,
    /// `inputs = [a, b, requant(1 entry)]`.
    Mul,
    /// `inputs = [x, requant(1 entry)]`.
    GlobalAvgPool,
    /// `inputs = [x, lut]`.
    Lut,
    /// Channel concatenation `inputs = [a, b, requant(a, b; 2 entries, pre-scaled by 2^-20)]`.
    Concat,
    /// Copy `inputs = [x]` into an output of the same shape and quantisation (writes recurrent state).
    Copy,
}

impl OpCode {
    fn from_u8(b: u8) -> Option<Self> {
        Some(match b {
            1 => Self::Conv2d,
            2 => Self::FullyConnected,
            3 => Self::Add,
            4 => Self::Mul,
            5 => Self::GlobalAvgPool,
            6 => Self::Lut,
            7 => Self::Concat,
            8 => Self::Copy,
            _ => return None,
        })
    }
}

/// A parsed op record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Op {
    /// Which kernel.
    pub code: OpCode,
    /// Output clamp low.
    pub act_min: i8,
    /// Output clamp high.
    pub act_max: i8,
    /// Input tensor ids (`u32::MAX` when unused).
    pub inputs: [u32; 4],
    /// Output tensor id.
    pub output: u32,
    /// Kernel parameters (see [`OpCode`]).
    pub params: [u16; 8],
}

fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?))
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

fn i32_at(b: &[u8], at: usize) -> Option<i32> {
    Some(i32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

/// A validated blob borrowing its bytes.
#[derive(Clone, Debug)]
pub struct Blob<'a> {
    bytes: &'a [u8],
    /// Opaque hash of the float model the blob was exported from.
    pub model_hash: u64,
    /// Arena bytes [`Blob::run`] needs.
    pub arena_len: usize,
    n_tensors: usize,
    n_ops: usize,
    tensors_off: usize,
    ops_off: usize,
    data: Range<usize>,
    /// Number of network inputs.
    pub n_inputs: usize,
    /// Network input tensor ids (the first `n_inputs`).
    pub inputs: [u32; MAX_INPUTS],
    /// Normalisation tensor id of each input (`u32::MAX`: none).
    pub input_norms: [u32; MAX_INPUTS],
    /// Network output tensor id.
    pub output: u32,
}

impl<'a> Blob<'a> {
    /// Parses and validates `bytes` (see the module docs).
    pub fn parse(bytes: &'a [u8]) -> Result<Self, BlobError> {
        let h = bytes.get(..HEADER_LEN).ok_or(BlobError::Length)?;
        if h.get(..8) != Some(&MAGIC[..]) {
            return Err(BlobError::Magic);
        }
        let field = |at| u32_at(h, at).ok_or(BlobError::Length);
        let version = field(8)?;
        if !(MIN_VERSION..=VERSION).contains(&version) {
            return Err(BlobError::Version(version));
        }
        let total = field(16)? as usize;
        if total != bytes.len() {
            return Err(BlobError::Length);
        }
        if field(12)? != crc32(bytes.get(16..).ok_or(BlobError::Length)?) {
            return Err(BlobError::Crc);
        }
        let model_hash = u64::from(field(20)?) | u64::from(field(24)?) << 32;
        let (n_tensors, n_ops) = (field(32)? as usize, field(36)? as usize);
        let (tensors_off, ops_off) = (field(40)? as usize, field(44)? as usize);
        let (data_off, data_len) = (field(48)? as usize, field(52)? as usize);
        let section = |off: usize, len: usize| {
            off.is_multiple_of(8) && off >= HEADER_LEN && off.checked_add(len).is_some_and(|e| e <= total)
        };
        if n_tensors > MAX_RECORDS
            || n_ops > MAX_RECORDS
            || !section(tensors_off, n_tensors * TENSOR_LEN)
            || !section(ops_off, n_ops * OP_LEN)
            || !section(data_off, data_len)
        {
            return Err(BlobError::Section);
        }
        let blob = Self {
            bytes,
            model_hash,
            arena_len: field(28)? as usize,
            n_tensors,
            n_ops,
            tensors_off,
            ops_off,
            data: data_off..data_off + data_len,
            n_inputs: field(56)? as usize,
            inputs: core::array::from_fn(|k| u32_at(bytes, 64 + 4 * k).unwrap_or(u32::MAX)),
            input_norms: core::array::from_fn(|k| u32_at(bytes, 80 + 4 * k).unwrap_or(u32::MAX)),
            output: field(60)?,
        };
        if !(1..=MAX_INPUTS).contains(&blob.n_inputs) {
            return Err(BlobError::Io);
        }
        for i in 0..n_tensors {
            blob.validate_tensor(i)?;
        }
        let activation = |id: u32| blob.tensor(id).filter(|t| t.kind == TensorKind::Activation);
        let ins = &blob.inputs[..blob.n_inputs];
        let disjoint = ins.iter().enumerate().all(|(i, &a)| {
            ins[i + 1..].iter().all(|&b| match (activation(a), activation(b)) {
                (Some(x), Some(y)) => x.range().end <= y.range().start || y.range().end <= x.range().start,
                _ => false,
            })
        });
        if ins.iter().any(|&id| activation(id).is_none()) || activation(blob.output).is_none() || !disjoint {
            return Err(BlobError::Io);
        }
        for (k, &id) in blob.input_norms.iter().enumerate() {
            let len = |t: Tensor| t.elems() / 3;
            let fits = match (id, blob.tensor(blob.inputs[k]).filter(|_| k < blob.n_inputs)) {
                (u32::MAX, _) => true,
                (id, Some(x)) => blob
                    .tensor(id)
                    .filter(|t| t.kind == TensorKind::InputNorm && t.dims[1] == 3)
                    .is_some_and(|t| len(t) == 1 || len(t) == x.elems()),
                _ => false,
            };
            if !fits {
                return Err(BlobError::Io);
            }
        }
        for s in (0..n_tensors as u32).filter_map(|i| blob.tensor(i)).filter(|t| t.kind == TensorKind::State) {
            let mut shared = (0..n_tensors as u32).filter_map(|i| blob.tensor(i)).filter(|t| t.in_arena() && *t != s);
            if shared.any(|t| !t.disjoint(&s)) {
                return Err(BlobError::Buffers);
            }
        }
        for i in 0..n_ops {
            blob.validate_op(i)?;
        }
        Ok(blob)
    }

    /// Number of tensors.
    pub fn n_tensors(&self) -> usize {
        self.n_tensors
    }

    /// Number of ops.
    pub fn n_ops(&self) -> usize {
        self.n_ops
    }

    /// Tensor `id`, if it exists and its record reads (validated ones always do).
    pub fn tensor(&self, id: u32) -> Option<Tensor> {
        let id = id as usize;
        if id >= self.n_tensors {
            return None;
        }
        let r = self.bytes.get(self.tensors_off + id * TENSOR_LEN..)?.get(..TENSOR_LEN)?;
        Some(Tensor {
            kind: TensorKind::from_u8(r[0])?,
            dims: [u16_at(r, 4)?, u16_at(r, 6)?, u16_at(r, 8)?, u16_at(r, 10)?],
            offset: u32_at(r, 12)?,
            len: u32_at(r, 16)?,
            scale: f32::from_bits(u32_at(r, 20)?),
            zero_point: i32_at(r, 24)?,
        })
    }

    /// Op `i`, if it exists and its record reads.
    pub fn op(&self, i: usize) -> Option<Op> {
        if i >= self.n_ops {
            return None;
        }
        let r = self.bytes.get(self.ops_off + i * OP_LEN..)?.get(..OP_LEN)?;
        Some(Op {
            code: OpCode::from_u8(r[0])?,
            act_min: r[1] as i8,
            act_max: r[2] as i8,
            inputs: [u32_at(r, 4)?, u32_at(r, 8)?, u32_at(r, 12)?, u32_at(r, 16)?],
            output: u32_at(r, 20)?,
            params: core::array::from_fn(|k| u16_at(r, 24 + 2 * k).unwrap_or(0)),
        })
    }

    fn validate_tensor(&self, i: usize) -> Result<(), BlobError> {
        let bad = BlobError::Tensor(i as u32);
        let t = self.tensor(i as u32).ok_or(bad)?;
        if t.dims.contains(&0) || t.elems().checked_mul(t.kind.elem_bytes()) != Some(t.len as usize) {
            return Err(bad);
        }
        let end = (t.offset as usize).checked_add(t.len as usize).ok_or(bad)?;
        let fits = match t.kind {
            TensorKind::Activation | TensorKind::State => {
                end <= self.arena_len && t.scale.is_finite() && t.scale > 0.0 && t.dims[3] == 1
            }
            TensorKind::Lut => t.len == 256 && end <= self.data.len(),
            _ => end <= self.data.len(),
        };
        if !fits || !(-128..=127).contains(&t.zero_point) && t.in_arena() {
            return Err(bad);
        }
        Ok(())
    }

    fn const_bytes(&self, t: &Tensor) -> &'a [u8] {
        let r = t.range();
        self.bytes.get(self.data.start + r.start..self.data.start + r.end).unwrap_or(&[])
    }

    fn validate_op(&self, i: usize) -> Result<(), BlobError> {
        let bad = BlobError::Op(i as u32);
        let op = self.op(i).ok_or(bad)?;
        let get = |k: usize, kind: TensorKind| self.tensor(op.inputs[k]).filter(|t| t.kind == kind).ok_or(bad);
        let arena = |k: usize| self.tensor(op.inputs[k]).filter(Tensor::in_arena).ok_or(bad);
        let out = self.tensor(op.output).filter(Tensor::in_arena).ok_or(bad)?;
        if op.act_min > op.act_max {
            return Err(bad);
        }
        let requant_entries = |t: &Tensor| t.len as usize / 8;
        let valid_requant = |t: &Tensor| {
            let b = self.const_bytes(t);
            (0..requant_entries(t)).all(|k| {
                let shift = i32_at(b, 8 * k + 4).unwrap_or(i32::MIN);
                (Requant::MIN_SHIFT..=Requant::MAX_SHIFT).contains(&shift)
            })
        };
        let x = arena(0)?;
        let disjoint = |a: &Tensor| a.disjoint(&out);
        if !disjoint(&x) {
            return Err(bad);
        }
        let ok = match op.code {
            OpCode::Conv2d | OpCode::FullyConnected => {
                let (w, b, rq) =
                    (get(1, TensorKind::ConstI8)?, get(2, TensorKind::ConstI32)?, get(3, TensorKind::Requant)?);
                let oc = out.hwc()[2];
                let shapes = match op.code {
                    OpCode::Conv2d => self.conv(&op, &x, &out).is_some_and(|c| {
                        let [kh, kw] = c.kernel_hw;
                        let weights = [kh, kw, c.in_hwc[2] / c.groups].iter().try_fold(oc, |a, &d| a.checked_mul(d));
                        // Layout 1 (`[in][out]`) is for plain pointwise convolutions only, layout 2
                        // (`[kh][kw][in][out]`) for one group and patches the kernel gathers.
                        let layout_ok = match op.params[7] {
                            0 => true,
                            1 => {
                                c.kernel_hw == [1, 1]
                                    && c.stride_hw == [1, 1]
                                    && c.pad_tl == [0, 0]
                                    && c.groups == 1
                                    && c.in_hwc[..2] == c.out_hwc[..2]
                            }
                            2 => c.groups == 1 && c.patch_len() <= kernels::MAX_PATCH,
                            _ => false,
                        };
                        weights == Some(w.elems()) && layout_ok
                    }),
                    _ => out.elems() == oc && x.elems().checked_mul(oc) == Some(w.elems()),
                };
                shapes && b.elems() == oc && requant_entries(&rq) == oc && oc <= MAX_CHANNELS && valid_requant(&rq)
            }
            OpCode::Add | OpCode::Mul => {
                let (b, rq) = (arena(1)?, get(2, TensorKind::Requant)?);
                let entries = if op.code == OpCode::Add { 2 } else { 1 };
                // Mul also scales every pixel's channels by one `[1, 1, c]` vector (squeeze-excite).
                let per_channel = op.code == OpCode::Mul && b.dims == [1, 1, x.dims[2], 1];
                (b.dims == x.dims || per_channel)
                    && out.dims == x.dims
                    && disjoint(&b)
                    && requant_entries(&rq) == entries
                    && valid_requant(&rq)
            }
            OpCode::GlobalAvgPool => {
                let rq = get(1, TensorKind::Requant)?;
                out.dims == [1, 1, x.dims[2], 1] && requant_entries(&rq) == 1 && valid_requant(&rq)
            }
            OpCode::Lut => get(1, TensorKind::Lut).is_ok() && out.dims == x.dims,
            OpCode::Concat => {
                let (b, rq) = (arena(1)?, get(2, TensorKind::Requant)?);
                let channels = usize::from(x.dims[2]) + usize::from(b.dims[2]);
                x.dims[..2] == b.dims[..2]
                    && out.dims[..2] == x.dims[..2]
                    && usize::from(out.dims[2]) == channels
                    && disjoint(&b)
                    && requant_entries(&rq) == 2
                    && valid_requant(&rq)
            }
            OpCode::Copy => out.dims == x.dims && out.scale == x.scale && out.zero_point == x.zero_point,
        };
        if ok { Ok(()) } else { Err(bad) }
    }

    fn conv(&self, op: &Op, x: &Tensor, out: &Tensor) -> Option<Conv2d> {
        let p = op.params.map(usize::from);
        let c = Conv2d {
            in_hwc: x.hwc(),
            out_hwc: out.hwc(),
            kernel_hw: [p[0], p[1]],
            stride_hw: [p[2], p[3]],
            pad_tl: [p[4], p[5]],
            groups: p[6],
            input_zp: x.zero_point,
            output_zp: out.zero_point,
            act_min: op.act_min,
            act_max: op.act_max,
        };
        let [ic, oc, g] = [c.in_hwc[2], c.out_hwc[2], c.groups];
        // Every output window starts inside the (top/left padded) input.
        let starts_inside =
            |o: usize, s: usize, i: usize, pad: usize| (o - 1).checked_mul(s).is_some_and(|v| v < i + pad);
        let depthwise_fits = !(g == ic && g == oc) || p[0] * p[1] <= kernels::MAX_DEPTHWISE_TAPS;
        let ok = g >= 1
            && depthwise_fits
            && ic % g == 0
            && oc % g == 0
            && p[0] >= 1
            && p[1] >= 1
            && p[2] >= 1
            && p[3] >= 1
            && starts_inside(c.out_hwc[0], p[2], c.in_hwc[0], p[4])
            && starts_inside(c.out_hwc[1], p[3], c.in_hwc[1], p[5]);
        ok.then_some(c)
    }

    /// The normalisation of network input `k`.
    pub fn input_norm(&self, k: usize) -> InputNorm<'a> {
        let t = self.input_norms.get(k).and_then(|&id| self.tensor(id)).filter(|t| t.kind == TensorKind::InputNorm);
        InputNorm { triples: t.map_or(&[], |t| self.const_bytes(&t)) }
    }

    /// Sets every recurrent state tensor in `arena` to its zero point (real value 0): the start of a
    /// sequence. Does nothing on an arena of the wrong length.
    pub fn reset_state(&self, arena: &mut [i8]) {
        if arena.len() != self.arena_len {
            return;
        }
        for t in (0..self.n_tensors as u32).filter_map(|i| self.tensor(i)).filter(|t| t.kind == TensorKind::State) {
            if let Some(region) = arena.get_mut(t.range()) {
                region.fill(t.zero_point as i8);
            }
        }
    }

    /// Multiply-accumulates of one inference.
    pub fn macs(&self) -> usize {
        (0..self.n_ops)
            .filter_map(|i| self.op(i))
            .map(|op| match op.code {
                OpCode::Conv2d => match (self.tensor(op.inputs[0]), self.tensor(op.output)) {
                    (Some(x), Some(o)) => self.conv(&op, &x, &o).map_or(0, |c| c.macs()),
                    _ => 0,
                },
                OpCode::FullyConnected => self.tensor(op.inputs[1]).map_or(0, |w| w.elems()),
                _ => 0,
            })
            .sum()
    }

    /// Runs the network: `inputs[k]` into input tensor `k`, every op in order over `arena` (length
    /// [`Blob::arena_len`]), the output tensor into `output`. Recurrent state is read from and left in
    /// `arena`, so consecutive runs over the same arena are consecutive time steps.
    pub fn run(&self, arena: &mut [i8], inputs: &[&[i8]], output: &mut [i8]) -> Result<(), BlobError> {
        self.run_with(arena, inputs, output, |_| {})
    }

    /// [`Blob::run`] that calls `before_op(i)` before op `i` runs and `before_op(n_ops)` after the
    /// last: a caller with a clock can time every op (`evpilot bench infer --per-op`).
    pub fn run_with(
        &self,
        arena: &mut [i8],
        inputs: &[&[i8]],
        output: &mut [i8],
        mut before_op: impl FnMut(usize),
    ) -> Result<(), BlobError> {
        let out = self.tensor(self.output).ok_or(BlobError::Io)?;
        if arena.len() != self.arena_len || inputs.len() != self.n_inputs || output.len() != out.len as usize {
            return Err(BlobError::Buffers);
        }
        for (&id, data) in self.inputs.iter().zip(inputs) {
            let t = self.tensor(id).ok_or(BlobError::Io)?;
            if data.len() != t.len as usize {
                return Err(BlobError::Buffers);
            }
            arena.get_mut(t.range()).ok_or(BlobError::Io)?.copy_from_slice(data);
        }
        for i in 0..self.n_ops {
            before_op(i);
            self.run_op(i, arena).ok_or(BlobError::Op(i as u32))?;
        }
        before_op(self.n_ops);
        output.copy_from_slice(arena.get(out.range()).ok_or(BlobError::Io)?);
        Ok(())
    }

    fn requant_table(&self, t: &Tensor, out: &mut [Requant]) -> Option<usize> {
        let b = self.const_bytes(t);
        let n = t.len as usize / 8;
        for (k, slot) in out.iter_mut().enumerate().take(n) {
            *slot = Requant { multiplier: i32_at(b, 8 * k)?, shift: i32_at(b, 8 * k + 4)? };
        }
        Some(n)
    }

    fn run_op(&self, i: usize, arena: &mut [i8]) -> Option<()> {
        let op = self.op(i)?;
        let t = |k: usize| self.tensor(op.inputs[k]);
        let out_t = self.tensor(op.output)?;
        let (before, rest) = arena.split_at_mut_checked(out_t.offset as usize)?;
        let (out, after) = rest.split_at_mut_checked(out_t.len as usize)?;
        let split = out_t.offset as usize + out_t.len as usize;
        // Inputs never overlap the output (validated), so they lie wholly before or after it.
        let read = |r: Range<usize>| -> Option<&[i8]> {
            if r.end <= before.len() {
                before.get(r)
            } else {
                after.get(r.start.checked_sub(split)?..r.end.checked_sub(split)?)
            }
        };
        // Per-op staging of bias and requantisation (decoded from little-endian constants).
        let mut rq = [Requant { multiplier: 0, shift: 0 }; 2];
        match op.code {
            OpCode::Conv2d | OpCode::FullyConnected => {
                let (x, w, b, q) = (t(0)?, t(1)?, t(2)?, t(3)?);
                // Staged uninitialised: only the layer's own channels are decoded, so the 24 KiB
                // of stack are not zeroed for every layer.
                let mut bias_slots = [MaybeUninit::<i32>::uninit(); MAX_CHANNELS];
                let bb = self.const_bytes(&b);
                let bias = init_prefix(&mut bias_slots, (0..b.elems()).map(|k| i32_at(bb, 4 * k)))?;
                let mut rq_slots = [MaybeUninit::<Requant>::uninit(); MAX_CHANNELS];
                let qb = self.const_bytes(&q);
                let rq = init_prefix(
                    &mut rq_slots,
                    (0..q.len as usize / 8)
                        .map(|k| Some(Requant { multiplier: i32_at(qb, 8 * k)?, shift: i32_at(qb, 8 * k + 4)? })),
                )?;
                let weights = as_i8(self.const_bytes(&w));
                let input = read(x.range())?;
                if op.code == OpCode::Conv2d && op.params[7] == 1 {
                    let [h, w, c] = x.hwc();
                    let pw = Pointwise {
                        pixels: h * w,
                        in_c: c,
                        out_c: out_t.hwc()[2],
                        input_zp: x.zero_point,
                        output_zp: out_t.zero_point,
                        act_min: op.act_min,
                        act_max: op.act_max,
                    };
                    pw.run(input, weights, bias, rq, out).ok()
                } else if op.code == OpCode::Conv2d && op.params[7] == 2 {
                    self.conv(&op, &x, &out_t)?.run_in_major(input, weights, bias, rq, out).ok()
                } else if op.code == OpCode::Conv2d {
                    self.conv(&op, &x, &out_t)?.run(input, weights, bias, rq, out).ok()
                } else {
                    let fc = FullyConnected {
                        in_len: x.elems(),
                        out_len: out_t.elems(),
                        input_zp: x.zero_point,
                        output_zp: out_t.zero_point,
                        act_min: op.act_min,
                        act_max: op.act_max,
                    };
                    fc.run(input, weights, bias, rq, out).ok()
                }
            }
            OpCode::Add => {
                let (a, b, q) = (t(0)?, t(1)?, t(2)?);
                self.requant_table(&q, &mut rq)?;
                let qa = Operand { zero_point: a.zero_point, requant: rq[0] };
                let qb = Operand { zero_point: b.zero_point, requant: rq[1] };
                kernels::add(read(a.range())?, qa, read(b.range())?, qb, out_t.zero_point, out).ok()
            }
            OpCode::Mul => {
                let (a, b, q) = (t(0)?, t(1)?, t(2)?);
                self.requant_table(&q, &mut rq)?;
                kernels::mul(
                    read(a.range())?,
                    a.zero_point,
                    read(b.range())?,
                    b.zero_point,
                    rq[0],
                    out_t.zero_point,
                    out,
                )
                .ok()
            }
            OpCode::GlobalAvgPool => {
                let (x, q) = (t(0)?, t(1)?);
                self.requant_table(&q, &mut rq)?;
                kernels::global_avg_pool(read(x.range())?, x.hwc(), x.zero_point, rq[0], out_t.zero_point, out).ok()
            }
            OpCode::Concat => {
                let (a, b, q) = (t(0)?, t(1)?, t(2)?);
                self.requant_table(&q, &mut rq)?;
                let pixels = usize::from(a.dims[0]) * usize::from(a.dims[1]);
                let parts = [
                    (read(a.range())?, usize::from(a.dims[2]), Operand { zero_point: a.zero_point, requant: rq[0] }),
                    (read(b.range())?, usize::from(b.dims[2]), Operand { zero_point: b.zero_point, requant: rq[1] }),
                ];
                kernels::concat_channels(&parts, pixels, out_t.zero_point, out).ok()
            }
            OpCode::Copy => {
                out.copy_from_slice(read(t(0)?.range())?);
                Some(())
            }
            OpCode::Lut => {
                let (x, l) = (t(0)?, t(1)?);
                let lut_bytes: &[u8; 256] = self.const_bytes(&l).try_into().ok()?;
                let lut: [i8; 256] = core::array::from_fn(|k| lut_bytes[k] as i8);
                kernels::apply_lut(&lut, read(x.range())?, out).ok()
            }
        }
    }
}

/// The blob's int8 constants, stored as bytes, as `i8`.
/// Writes the items into the first slots and returns them as initialised; `None` if an item is
/// `None` or there are more items than slots.
fn init_prefix<T: Copy>(slots: &mut [MaybeUninit<T>], items: impl Iterator<Item = Option<T>>) -> Option<&[T]> {
    let mut n = 0;
    for item in items {
        slots.get_mut(n)?.write(item?);
        n += 1;
    }
    // SAFETY: the first `n` slots were written just above, and `MaybeUninit<T>` has `T`'s layout.
    Some(unsafe { core::slice::from_raw_parts(slots.as_ptr().cast::<T>(), n) })
}

fn as_i8(bytes: &[u8]) -> &[i8] {
    // SAFETY: `u8` and `i8` have the same size, alignment and validity, and the borrow is kept.
    unsafe { core::slice::from_raw_parts(bytes.as_ptr().cast::<i8>(), bytes.len()) }
}

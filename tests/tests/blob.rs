//! The weight blob end to end: written by `evpilot-export`, parsed and run by `evpilot-core`, equal to
//! calling the kernels directly; malformed blobs are rejected without panics.

use evpilot_core::blob::{Blob, BlobError, OpCode};
use evpilot_core::kernels::{self, Conv2d, FullyConnected};
use evpilot_core::quant::Requant;
use evpilot_export::BlobBuilder;
use proptest::prelude::*;

struct Net {
    blob: Vec<u8>,
    conv: Conv2d,
    w1: Vec<i8>,
    b1: Vec<i32>,
    rq1: Vec<Requant>,
    lut: [i8; 256],
    gap_rq: Requant,
    w2: Vec<i8>,
    b2: Vec<i32>,
    rq2: Vec<Requant>,
}

fn rng_i8(seed: &mut u64) -> i8 {
    *seed ^= *seed << 13;
    *seed ^= *seed >> 7;
    *seed ^= *seed << 17;
    (*seed >> 56) as i8
}

/// conv 3×3/2 (8×8×3 → 4×4×6, ReLU) → LUT → global average pool → FC (6 → 4).
fn net() -> Net {
    let mut s = 0x1234_5678_9abc_def1u64;
    let conv = Conv2d {
        in_hwc: [8, 8, 3],
        out_hwc: [4, 4, 6],
        kernel_hw: [3, 3],
        stride_hw: [2, 2],
        pad_tl: [1, 1],
        groups: 1,
        input_zp: -3,
        output_zp: -128,
        act_min: -128,
        act_max: 127,
    };
    let w1: Vec<i8> = (0..conv.weight_len()).map(|_| rng_i8(&mut s)).collect();
    let b1: Vec<i32> = (0..6).map(|i| 100 * i - 250).collect();
    let rq1: Vec<Requant> = (0..6).map(|i| Requant::from_real(0.002 + 0.0005 * f64::from(i)).unwrap()).collect();
    let mut lut = [0i8; 256];
    for (i, v) in lut.iter_mut().enumerate() {
        *v = ((i as i32 - 128) / 2) as i8;
    }
    let gap_rq = Requant::from_real(1.0 / 16.0).unwrap();
    let w2: Vec<i8> = (0..24).map(|_| rng_i8(&mut s)).collect();
    let b2 = vec![10, -20, 30, -40];
    let rq2: Vec<Requant> = (0..4).map(|_| Requant::from_real(0.01).unwrap()).collect();

    let mut b = BlobBuilder::new(0xfeed_beef);
    let x = b.activation([8, 8, 3], 0.05, -3);
    let h1 = b.activation([4, 4, 6], 0.1, -128);
    let h2 = b.activation([4, 4, 6], 0.1, 0);
    let g = b.activation([1, 1, 6], 0.1, 0);
    let y = b.activation([1, 1, 4], 0.02, 0);
    let tw1 = b.weights(&[6, 3, 3, 3], &w1);
    let tb1 = b.bias(&b1);
    let tq1 = b.requant(&rq1);
    b.op(OpCode::Conv2d, (-128, 127), &[x, tw1, tb1, tq1], h1, [3, 3, 2, 2, 1, 1, 1, 0]);
    let tl = b.lut(&lut);
    b.op(OpCode::Lut, (-128, 127), &[h1, tl], h2, [0; 8]);
    let tg = b.requant(&[gap_rq]);
    b.op(OpCode::GlobalAvgPool, (-128, 127), &[h2, tg], g, [0; 8]);
    let tw2 = b.weights(&[4, 6], &w2);
    let tb2 = b.bias(&b2);
    let tq2 = b.requant(&rq2);
    b.op(OpCode::FullyConnected, (-128, 127), &[g, tw2, tb2, tq2], y, [0; 8]);
    Net { blob: b.finish(&[x], y).unwrap(), conv, w1, b1, rq1, lut, gap_rq, w2, b2, rq2 }
}

fn input() -> Vec<i8> {
    let mut s = 99u64;
    (0..192).map(|_| rng_i8(&mut s)).collect()
}

#[test]
fn blob_inference_equals_the_kernels_called_directly() {
    let n = net();
    let blob = Blob::parse(&n.blob).unwrap();
    assert_eq!(blob.model_hash, 0xfeed_beef);
    assert_eq!(blob.macs(), n.conv.macs() + 24);
    let mut arena = vec![0i8; blob.arena_len];
    let mut out = [0i8; 4];
    blob.run(&mut arena, &[&input()], &mut out).unwrap();

    let mut h1 = [0i8; 96];
    n.conv.run(&input(), &n.w1, &n.b1, &n.rq1, &mut h1).unwrap();
    let pre = h1;
    kernels::apply_lut(&n.lut, &pre, &mut h1).unwrap();
    let mut g = [0i8; 6];
    kernels::global_avg_pool(&h1, [4, 4, 6], 0, n.gap_rq, 0, &mut g).unwrap();
    let fc = FullyConnected { in_len: 6, out_len: 4, input_zp: 0, output_zp: 0, act_min: -128, act_max: 127 };
    let mut expect = [0i8; 4];
    fc.run(&g, &n.w2, &n.b2, &n.rq2, &mut expect).unwrap();
    assert_eq!(out, expect);
    assert!(out.iter().any(|&v| v != 0), "a degenerate network would hide errors");
    assert_eq!(blob.run(&mut arena[1..], &[&input()], &mut out), Err(BlobError::Buffers));
    assert_eq!(blob.run(&mut arena, &[], &mut out), Err(BlobError::Buffers));
}

#[test]
fn every_single_byte_error_and_truncation_is_rejected() {
    let n = net();
    for i in 0..n.blob.len() {
        let mut bad = n.blob.clone();
        bad[i] ^= 0x5a;
        assert!(Blob::parse(&bad).is_err(), "flipped byte {i} accepted");
    }
    for len in [0, 7, 63, 64, n.blob.len() - 1] {
        assert!(Blob::parse(&n.blob[..len]).is_err(), "truncated to {len} accepted");
    }
    let mut bad = n.blob.clone();
    bad[8] = 1;
    let crc = evpilot_core::blob::crc32(&bad[16..]);
    bad[12..16].copy_from_slice(&crc.to_le_bytes());
    assert_eq!(Blob::parse(&bad).unwrap_err(), BlobError::Version(1), "version 1 blobs have no norms or state");
    // Version 2 (before conv weight layout 2) still reads; a version from the future does not.
    for (version, ok) in [(2u8, true), (4, false)] {
        bad[8] = version;
        let crc = evpilot_core::blob::crc32(&bad[16..]);
        bad[12..16].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(Blob::parse(&bad).is_ok(), ok, "version {version}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]
    /// Mutated blobs with a recomputed CRC (so the structural checks are what stands): parsing never
    /// panics, and a blob that parses runs without panicking.
    #[test]
    fn mutated_blobs_never_panic(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6)) {
        let n = net();
        let mut bad = n.blob.clone();
        for (at, v) in edits {
            let i = 16 + at % (bad.len() - 16);
            bad[i] = v;
        }
        let crc = evpilot_core::blob::crc32(&bad[16..]);
        bad[12..16].copy_from_slice(&crc.to_le_bytes());
        if let Ok(blob) = Blob::parse(&bad) {
            let mut arena = vec![0i8; blob.arena_len];
            let ins: Vec<Vec<i8>> = blob.inputs[..blob.n_inputs]
                .iter()
                .map(|&id| vec![1i8; blob.tensor(id).map_or(0, |t| t.len as usize)])
                .collect();
            let refs: Vec<&[i8]> = ins.iter().map(Vec::as_slice).collect();
            let outp = blob.tensor(blob.output).map_or(0, |t| t.len as usize);
            let mut out = vec![0i8; outp];
            let _ = blob.run(&mut arena, &refs, &mut out);
        }
    }
}

/// Edits a field of a valid blob and recomputes the CRC, so that only the structural checks stand.
fn edited(blob: &[u8], at: usize, bytes: &[u8]) -> Vec<u8> {
    let mut b = blob.to_vec();
    b[at..at + bytes.len()].copy_from_slice(bytes);
    let crc = evpilot_core::blob::crc32(&b[16..]);
    b[12..16].copy_from_slice(&crc.to_le_bytes());
    b
}

#[test]
fn structural_checks_reject_what_the_crc_cannot_see() {
    let n = net();
    let u32_at = |at: usize| u32::from_le_bytes(n.blob[at..at + 4].try_into().unwrap()) as usize;
    let (tensors, ops, data) = (u32_at(40), u32_at(44), u32_at(48));
    let tensor = |id: usize| tensors + 32 * id;
    // Ids in `net()`: x 0, h1 1, h2 2, g 3, y 4, conv weights 5, bias 6, requant 7, lut 8, ...
    assert!(Blob::parse(&n.blob).is_ok());
    // Unknown tensor kind.
    assert_eq!(Blob::parse(&edited(&n.blob, tensor(0), &[9])).unwrap_err(), BlobError::Tensor(0));
    // A 4-D activation (dims[3] = 2, length doubled to match): activations are [h, w, c, 1].
    let mut b = edited(&n.blob, tensor(3) + 10, &2u16.to_le_bytes());
    b = edited(&b, tensor(3) + 16, &12u32.to_le_bytes());
    assert_eq!(Blob::parse(&b).unwrap_err(), BlobError::Tensor(3));
    // An activation past the arena.
    assert_eq!(
        Blob::parse(&edited(&n.blob, tensor(4) + 12, &10_000u32.to_le_bytes())).unwrap_err(),
        BlobError::Tensor(4)
    );
    // The conv writing over its own input.
    assert_eq!(Blob::parse(&edited(&n.blob, ops + 20, &0u32.to_le_bytes())).unwrap_err(), BlobError::Op(0));
    // The conv reading a constant as its input.
    assert_eq!(Blob::parse(&edited(&n.blob, ops + 4, &5u32.to_le_bytes())).unwrap_err(), BlobError::Op(0));
    // A stride whose windows start past the input.
    assert_eq!(Blob::parse(&edited(&n.blob, ops + 28, &4u16.to_le_bytes())).unwrap_err(), BlobError::Op(0));
    // A requantisation shift outside the supported range.
    let rq_off = u32_at(tensor(7) + 12);
    assert_eq!(Blob::parse(&edited(&n.blob, data + rq_off + 4, &99i32.to_le_bytes())).unwrap_err(), BlobError::Op(0));
    // An output clamp with min > max.
    assert_eq!(Blob::parse(&edited(&n.blob, ops + 1, &[10, 5])).unwrap_err(), BlobError::Op(0));
    // Input id pointing at a constant, and an input count out of range.
    assert_eq!(Blob::parse(&edited(&n.blob, 64, &5u32.to_le_bytes())).unwrap_err(), BlobError::Io);
    assert_eq!(Blob::parse(&edited(&n.blob, 56, &0u32.to_le_bytes())).unwrap_err(), BlobError::Io);
    assert_eq!(Blob::parse(&edited(&n.blob, 56, &5u32.to_le_bytes())).unwrap_err(), BlobError::Io);
}

#[test]
fn two_inputs_and_concat_like_the_student_decoder() {
    let (bytes, w_v, w_h) = evpilot_tests::student_like();
    let blob = Blob::parse(&bytes).unwrap();
    assert_eq!(blob.n_inputs, 2);

    let ev: Vec<i8> = (0..12).map(|i| (i * 9 % 50) as i8).collect();
    let vec_in: Vec<i8> = vec![20, -10, 5, 0, 30, -40, 15];
    let mut arena = vec![0i8; blob.arena_len];
    let mut out = [0i8; 4];
    blob.run(&mut arena, &[&ev, &vec_in], &mut out).unwrap();

    // The same network with the kernels called directly.
    let mut pooled_d = [0i8; 3];
    kernels::global_avg_pool(&ev, [2, 2, 3], 0, Requant::from_real(0.25).unwrap(), 0, &mut pooled_d).unwrap();
    let fc_v = FullyConnected { in_len: 7, out_len: 5, input_zp: 0, output_zp: 0, act_min: 0, act_max: 127 };
    let mut vfeat_d = [0i8; 5];
    fc_v.run(&vec_in, &w_v, &[0; 5], &[Requant::from_real(0.01).unwrap(); 5], &mut vfeat_d).unwrap();
    let half = Requant::from_real(1.0 / f64::from(1u32 << kernels::ADD_LEFT_SHIFT)).unwrap();
    let op = kernels::Operand { zero_point: 0, requant: half };
    let mut fused_d = [0i8; 8];
    kernels::concat_channels(&[(&pooled_d, 3, op), (&vfeat_d, 5, op)], 1, 0, &mut fused_d).unwrap();
    let fc_h = FullyConnected { in_len: 8, out_len: 4, input_zp: 0, output_zp: 0, act_min: -128, act_max: 127 };
    let mut expect = [0i8; 4];
    fc_h.run(&fused_d, &w_h, &[10, -10, 0, 5], &[Requant::from_real(0.256).unwrap(); 4], &mut expect).unwrap();
    assert_eq!(out, expect);
    assert_eq!(&fused_d[..3], &pooled_d, "concat keeps the first part in place");
}

#[test]
fn the_policy_step_quantises_its_inputs_and_scales_its_action() {
    use evpilot_core::ActionScaling;
    use evpilot_core::policy::{Policy, PolicyError};
    let (bytes, _, _) = evpilot_tests::student_like();
    let blob = Blob::parse(&bytes).unwrap();
    let scaling = ActionScaling::for_platform(0.752, 34.0, [6.0, 6.0, 2.0]);
    let counts: Vec<u16> = (0..12).map(|i| (i * 3) % 7).collect();
    let (cmd, prev) = ([1.0f32, -0.5, 0.25], [0.1f32, -0.2, 0.3, -0.4]);

    // By hand: counts clipped at 5 (the blob's event normalisation) / 0.1; the vector normalised per
    // element ((x − 0.1 i) · (1 + 0.5 i), clip 2) / 0.05; rounded half away from zero.
    let ev_q: Vec<i8> = counts.iter().map(|&c| (f32::from(c.min(5)) / 0.1).round() as i8).collect();
    let vec_q: Vec<i8> = cmd
        .iter()
        .chain(&prev)
        .enumerate()
        .map(|(i, &x)| (((x - 0.1 * i as f32) * (1.0 + 0.5 * i as f32)).clamp(-2.0, 2.0) / 0.05).round() as i8)
        .collect();
    assert!(vec_q.contains(&-40), "the clip is exercised: {vec_q:?}");
    let mut arena = vec![0i8; blob.arena_len];
    let mut out = [0i8; 4];
    blob.run(&mut arena, &[&ev_q, &vec_q], &mut out).unwrap();
    let want: [f32; 4] = out.map(|q| f32::from(q) / 128.0);

    let mut arena = vec![0i8; blob.arena_len];
    let mut policy = Policy::new(blob.clone(), &mut arena, scaling).unwrap();
    let mut scratch = vec![0i8; 12];
    let (action, command) = policy.step(&counts, &mut scratch, cmd, prev, &[]).unwrap();
    assert_eq!(action, want);
    assert_eq!(command, scaling.command(action).unwrap());
    assert_eq!(policy.step(&counts, &mut scratch, [f32::NAN, 0.0, 0.0], prev, &[]), Err(PolicyError::NonFinite));
    assert_eq!(policy.step(&counts, &mut scratch, cmd, prev, &[1.0]), Err(PolicyError::Shape));
    let single = net().blob;
    let mut arena2 = vec![0i8; Blob::parse(&single).unwrap().arena_len];
    assert!(matches!(Policy::new(Blob::parse(&single).unwrap(), &mut arena2, scaling), Err(PolicyError::Shape)));
}

/// `y_t = x_t + 0.5 · s_t` and `s_{t+1} = y_t` on a 1×1×4 tensor, with the state written by a copy and
/// a per-channel gain applied to it first; returns the blob and the state tensor id.
fn recurrent() -> (Vec<u8>, u32) {
    let mut b = BlobBuilder::new(3);
    let x = b.activation([1, 1, 4], 0.05, 0);
    let s = b.state([1, 1, 4], 0.05, 0);
    let gain = b.activation([1, 1, 4], 1.0 / 128.0, 0);
    let gained = b.activation([1, 1, 4], 0.05, 0);
    let y = b.activation([1, 1, 4], 0.05, 0);
    let copy = b.activation([1, 1, 4], 0.05, 0);
    let one = |m: f64| Requant::from_real(m).unwrap();
    // gain = 0.5 from the constant-free path: tanh LUT of x is not needed; a LUT maps every x to 64.
    let tl = b.lut(&[64i8; 256]);
    b.op(OpCode::Lut, (-128, 127), &[x, tl], gain, [0; 8]);
    let tq = b.requant(&[one(0.05 / 128.0 / 0.05)]);
    b.op(OpCode::Mul, (-128, 127), &[s, gain, tq], gained, [0; 8]);
    let unit = one(1.0 / f64::from(1u32 << kernels::ADD_LEFT_SHIFT));
    let tq_add = b.requant(&[unit, unit]);
    b.op(OpCode::Add, (-128, 127), &[x, gained, tq_add], y, [0; 8]);
    b.op(OpCode::Copy, (-128, 127), &[y], s, [0; 8]);
    b.op(OpCode::Copy, (-128, 127), &[y], copy, [0; 8]);
    (b.finish(&[x], copy).unwrap(), s)
}

#[test]
fn recurrent_state_persists_between_runs_until_reset() {
    let (bytes, _) = recurrent();
    let blob = Blob::parse(&bytes).unwrap();
    let mut arena = vec![0x55i8; blob.arena_len];
    blob.reset_state(&mut arena);
    let x = [20i8, -20, 7, 0];
    let mut y = [0i8; 4];
    let mut expect = [0i32; 4];
    for step in 0..4 {
        blob.run(&mut arena, &[&x], &mut y).unwrap();
        // y = x + round(0.5 · s), rounded half toward +∞ (the core's rule).
        expect = std::array::from_fn(|c| i32::from(x[c]) + (expect[c] + 1).div_euclid(2));
        assert_eq!(y.map(i32::from), expect, "step {step}");
    }
    blob.reset_state(&mut arena);
    blob.run(&mut arena, &[&x], &mut y).unwrap();
    assert_eq!(y, x, "a reset state contributes nothing");
}

#[test]
fn the_memory_plan_reuses_dead_space_but_never_the_state_region() {
    let n = net();
    let blob = Blob::parse(&n.blob).unwrap();
    // Bump allocation would need 192 + 96 + 96 + 8 + 8 bytes (8-aligned); h1 dies once the LUT has read
    // it, so the average pool's output can reuse its bytes, and x dies after the conv.
    assert!(blob.arena_len < 192 + 96 + 96 + 8 + 8, "arena {} bytes", blob.arena_len);
    assert!(blob.arena_len >= 192 + 96, "the conv's input and output are alive together");

    let (bytes, s) = recurrent();
    let blob = Blob::parse(&bytes).unwrap();
    let state = blob.tensor(s).unwrap();
    for id in (0..blob.n_tensors() as u32).filter(|&i| i != s) {
        let t = blob.tensor(id).unwrap();
        if t.in_arena() {
            assert!(t.offset + t.len <= state.offset || state.offset + state.len <= t.offset, "tensor {id} overlaps");
        }
    }
    // Moving an activation onto the state region is refused, as is a copy that changes quantisation.
    let tensors = u32::from_le_bytes(bytes[40..44].try_into().unwrap()) as usize;
    let moved = edited(&bytes, tensors + 32 * 2 + 12, &state.offset.to_le_bytes());
    assert_eq!(Blob::parse(&moved).unwrap_err(), BlobError::Buffers);
    let requantised = edited(&bytes, tensors + 32 * 5 + 20, &0.1f32.to_bits().to_le_bytes());
    assert!(matches!(Blob::parse(&requantised).unwrap_err(), BlobError::Op(_)));
}

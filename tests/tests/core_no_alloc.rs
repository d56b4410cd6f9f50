//! `evpilot-core` never allocates: a counting global allocator watches its hot paths (action scaling,
//! MSP and MAVLink encoding and decoding, int8 kernels, the blob interpreter and the policy step of
//! an exported student) and must see zero allocations.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use evpilot_core::kernels::{Conv2d, FullyConnected};
use evpilot_core::mav::{MAX_FRAME_LEN, MavDecoder, MavEndpoint, StateUpdate};
use evpilot_core::msp::{self, Decoder, Version};
use evpilot_core::quant::Requant;
use evpilot_core::{ActionScaling, CtbrCommand};

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; only counts (per thread, so parallel tests do not interfere).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_in(f: impl FnOnce()) -> usize {
    let before = ALLOCS.with(Cell::get);
    f();
    ALLOCS.with(Cell::get) - before
}

#[test]
fn hot_paths_do_not_allocate() {
    let scaling = ActionScaling::for_platform(0.752, 34.0, [6.0, 6.0, 2.0]);
    let mut dec = Decoder::<64>::new();
    let mut buf = [0u8; 64];
    let mut ep = MavEndpoint::new(42, 191, 1, 1);
    let mut mav_dec = MavDecoder::new();
    let mut mav_buf = [0u8; MAX_FRAME_LEN];
    let mut mav_frames = 0;
    let n = allocations_in(|| {
        for i in 0..1000 {
            let a = [(i as f32 / 500.0) - 1.0, 0.1, -0.2, 0.3];
            let cmd = scaling.command(a).unwrap_or(CtbrCommand { thrust_mps2: 0.0, rate_rad_s: [0.0; 3] });
            let back = scaling.action(&cmd).unwrap_or([0.0; 4]);
            let ch = [1000 + (back[0] * 400.0 + 500.0) as u16; 8];
            let version = if i % 2 == 0 { Version::V1 } else { Version::V2 };
            let len = msp::encode_set_raw_rc(version, &ch, &mut buf).unwrap_or(0);
            for &b in &buf[..len] {
                if let Some(Ok(f)) = dec.push(b) {
                    assert_eq!(f.command, msp::MSP_SET_RAW_RC);
                }
            }
            let len = if i % 50 == 0 {
                ep.heartbeat(&mut mav_buf).unwrap_or(0)
            } else {
                ep.set_attitude_target(i, &cmd, &scaling, &mut mav_buf).unwrap_or(0)
            };
            for &b in &mav_buf[..len] {
                if let Some(Ok(r)) = mav_dec.push(b) {
                    assert!(StateUpdate::from_message(&r.message).is_none());
                    mav_frames += 1;
                }
            }
        }
    });
    assert_eq!(dec.stats().frames, 1000);
    assert_eq!(mav_frames, 1000);
    assert_eq!(n, 0, "evpilot-core allocated {n} times");

    // Kernels on caller-provided buffers.
    let conv = Conv2d {
        in_hwc: [8, 8, 4],
        out_hwc: [4, 4, 8],
        kernel_hw: [3, 3],
        stride_hw: [2, 2],
        pad_tl: [1, 1],
        groups: 1,
        input_zp: 0,
        output_zp: 0,
        act_min: 0,
        act_max: 127,
    };
    let input = [3i8; 256];
    let weights = [1i8; 8 * 9 * 4];
    let rq = [Requant::from_real(0.01).unwrap_or(Requant { multiplier: 0, shift: 0 }); 8];
    let mut hidden = [0i8; 128];
    let fc = FullyConnected { in_len: 128, out_len: 8, input_zp: 0, output_zp: 0, act_min: -128, act_max: 127 };
    let fc_w = [1i8; 1024];
    let mut out = [0i8; 8];
    let n = allocations_in(|| {
        for _ in 0..100 {
            conv.run(&input, &weights, &[0; 8], &rq, &mut hidden).unwrap_or(());
            fc.run(&hidden, &fc_w, &[0; 8], &rq, &mut out).unwrap_or(());
        }
    });
    assert_eq!(n, 0, "kernels allocated {n} times");

    // The blob interpreter over a caller's arena.
    let mut b = evpilot_export::BlobBuilder::new(1);
    let x = b.activation([8, 8, 4], 0.1, 0);
    let h = b.activation([4, 4, 8], 0.1, 0);
    let tw = b.weights(&[8, 3, 3, 4], &weights);
    let tb = b.bias(&[0; 8]);
    let tq = b.requant(&rq);
    b.op(evpilot_core::blob::OpCode::Conv2d, (0, 127), &[x, tw, tb, tq], h, [3, 3, 2, 2, 1, 1, 1, 0]);
    let bytes = b.finish(&[x], h).unwrap_or_default();
    let blob = evpilot_core::blob::Blob::parse(&bytes).unwrap_or_else(|e| panic!("{e:?}"));
    let mut arena = vec![0i8; blob.arena_len];
    let mut y = [0i8; 128];
    let n = allocations_in(|| {
        for _ in 0..100 {
            blob.run(&mut arena, &[&input], &mut y).unwrap_or(());
        }
    });
    assert_eq!(n, 0, "the blob interpreter allocated {n} times");
    assert_eq!(y, hidden, "the blob runs the same conv");

    // The policy step of a two-input student-like blob.
    let (bytes, _, _) = evpilot_tests::student_like();
    let blob = evpilot_core::blob::Blob::parse(&bytes).unwrap_or_else(|e| panic!("{e:?}"));
    let mut arena = vec![0i8; blob.arena_len];
    let mut policy = evpilot_core::policy::Policy::new(blob, &mut arena, scaling).unwrap_or_else(|e| panic!("{e:?}"));
    let counts = [3u16; 12];
    let mut scratch = [0i8; 12];
    let mut last = None;
    let n = allocations_in(|| {
        for k in 0..100 {
            last = policy.step(&counts, &mut scratch, [1.0, 0.0, k as f32 * 0.01], [0.0; 4], &[]).ok();
        }
    });
    assert_eq!(n, 0, "the policy step allocated {n} times");
    assert!(last.is_some());
    assert!(out.iter().all(|&o| o > 0));

    // An exported student (squeeze-excite, pointwise and depthwise kernels, two ConvGRUs with their
    // state): resets and steps over the golden blob.
    let bytes = include_bytes!("../../firmware/core/tests/golden/tiny-student.evb");
    let blob = evpilot_core::blob::Blob::parse(bytes).unwrap_or_else(|e| panic!("{e:?}"));
    let mut arena = vec![0i8; blob.arena_len];
    let n_events = blob.tensor(blob.inputs[0]).map_or(0, |t| t.len as usize);
    let mut policy = evpilot_core::policy::Policy::new(blob, &mut arena, scaling).unwrap_or_else(|e| panic!("{e:?}"));
    let counts: Vec<u16> = (0..n_events).map(|i| (i % 5) as u16).collect();
    let mut scratch = vec![0i8; n_events];
    let state = vec![0.1f32; policy.vector_len() - 7];
    let mut actions = Vec::with_capacity(20);
    let n = allocations_in(|| {
        for k in 0..20 {
            if k == 10 {
                policy.reset();
            }
            let a = policy.step(&counts, &mut scratch, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0, k as f32 * 0.01], &state);
            actions.push(a.map(|(a, _)| a).ok());
        }
    });
    assert_eq!(n, 0, "the student's policy step allocated {n} times");
    assert!(actions.iter().all(Option::is_some));
    // The counter works: a Vec allocates.
    assert!(allocations_in(|| drop(std::hint::black_box(vec![1u8; 10]))) > 0);
}

//! Golden vectors: an exported student blob (`golden/tiny-student.evb`, written by the exporter's
//! test in `host/cli/src/export_cmd.rs`) and, per step, the event counts, the deployed vector and the
//! action the deployed step gave on x86-64 (`golden/tiny-student.txt`, `f32` bit patterns). This test
//! runs natively and under `qemu-aarch64` (`.ci/run`): the same bytes in must give the same bits out on
//! every target.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use evpilot_core::ActionScaling;
use evpilot_core::blob::Blob;
use evpilot_core::policy::Policy;

struct Step {
    starts: bool,
    counts: Vec<u16>,
    vector: Vec<f32>,
    action: [f32; 4],
}

fn floats(hex: &str) -> Vec<f32> {
    hex.split_whitespace().map(|h| f32::from_bits(u32::from_str_radix(h, 16).unwrap())).collect()
}

fn steps(text: &str) -> Vec<Step> {
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("evpilot-golden-v1"));
    let mut out = Vec::new();
    let field = |line: Option<&str>, key: &str| -> String {
        let line = line.unwrap_or_else(|| panic!("missing `{key}`"));
        line.strip_prefix(key).unwrap_or_else(|| panic!("`{line}` should start with `{key}`")).trim().to_owned()
    };
    while let Some(line) = lines.next() {
        let starts = field(Some(line), "step") == "1";
        let counts = field(lines.next(), "counts").split_whitespace().map(|c| c.parse().unwrap()).collect();
        let vector = floats(&field(lines.next(), "vector"));
        let a = floats(&field(lines.next(), "action"));
        out.push(Step { starts, counts, vector, action: [a[0], a[1], a[2], a[3]] });
    }
    out
}

#[test]
fn the_exported_student_gives_the_golden_actions_bit_for_bit() {
    let bytes = include_bytes!("golden/tiny-student.evb");
    let steps = steps(include_str!("golden/tiny-student.txt"));
    assert!(steps.len() >= 8 && steps.iter().filter(|s| s.starts).count() >= 2, "several sequences");
    let blob = Blob::parse(bytes).unwrap();
    let mut arena = vec![0i8; blob.arena_len];
    // The scaling does not change the action; any valid one will do.
    let scaling = ActionScaling::for_platform(0.752, 34.0, [6.0, 6.0, 2.0]);
    let mut policy = Policy::new(blob, &mut arena, scaling).unwrap();
    let mut scratch = vec![0i8; steps[0].counts.len()];
    let mut distinct = std::collections::BTreeSet::new();
    for (i, s) in steps.iter().enumerate() {
        if s.starts {
            policy.reset();
        }
        let v = &s.vector;
        let (action, _) =
            policy.step(&s.counts, &mut scratch, [v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]], &v[7..]).unwrap();
        assert_eq!(action.map(f32::to_bits), s.action.map(f32::to_bits), "step {i}");
        distinct.insert(action.map(f32::to_bits));
    }
    assert!(distinct.len() > steps.len() / 2, "the golden actions vary ({} distinct)", distinct.len());
}

#[test]
fn event_counts_are_quantised_by_the_input_contract_small_and_large() {
    let bytes = include_bytes!("golden/tiny-student.evb");
    let blob = Blob::parse(bytes).unwrap();
    let (offset, gain, clip) = blob.input_norm(0).shared().expect("one event clip for the whole stack");
    let t = blob.tensor(blob.inputs[0]).unwrap();
    let mut arena = vec![0i8; blob.arena_len];
    let mut policy = Policy::new(blob, &mut arena, ActionScaling::for_platform(0.752, 34.0, [6.0, 6.0, 2.0])).unwrap();
    // Every count up to 300 (the policy tabulates the small ones), then the top of the u16 range.
    let n = t.len as usize;
    let counts: Vec<u16> = (0..n).map(|i| if i < 301 { i as u16 } else { u16::MAX - (i % 7) as u16 }).collect();
    let mut scratch = vec![0i8; n];
    let vector = vec![0.0; policy.vector_len() - 7];
    policy.step(&counts, &mut scratch, [1.0, 0.0, 0.0], [0.0; 4], &vector).unwrap();
    for (&c, &q) in counts.iter().zip(&scratch) {
        // The contract (docs/formats.md): clip((c − offset)·gain), divide by the scale, round half
        // away from zero, add the zero point, saturate.
        let r = (((f32::from(c) - offset) * gain).clamp(-clip, clip) / t.scale).round() as i32;
        assert_eq!(i32::from(q), (r + t.zero_point).clamp(-128, 127), "count {c}");
    }
    assert!(scratch[..301].iter().collect::<std::collections::BTreeSet<_>>().len() > 3, "the counts span levels");
}

#[test]
fn the_per_op_hook_sees_every_op_and_changes_nothing() {
    let bytes = include_bytes!("golden/tiny-student.evb");
    let blob = Blob::parse(bytes).unwrap();
    let inputs: Vec<Vec<i8>> = (0..blob.n_inputs)
        .map(|k| (0..blob.tensor(blob.inputs[k]).unwrap().len).map(|i| (i % 7) as i8).collect())
        .collect();
    let refs: Vec<&[i8]> = inputs.iter().map(Vec::as_slice).collect();
    let out_len = blob.tensor(blob.output).unwrap().len as usize;
    let (mut a, mut b) = (vec![0i8; blob.arena_len], vec![0i8; blob.arena_len]);
    let (mut want, mut got) = (vec![0i8; out_len], vec![0i8; out_len]);
    let mut seen = Vec::new();
    for _ in 0..3 {
        blob.run(&mut a, &refs, &mut want).unwrap();
        seen.clear();
        blob.run_with(&mut b, &refs, &mut got, |i| seen.push(i)).unwrap();
        assert_eq!(got, want);
    }
    assert_eq!(seen, (0..=blob.n_ops()).collect::<Vec<_>>());
}

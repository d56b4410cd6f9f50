//! Helpers for evpilot's end-to-end tests (the tests themselves live in `tests/`): the Python peer
//! runner and a small student-like blob.

use std::io::Write;
use std::process::{Command, Stdio};

use evpilot_core::blob::OpCode;
use evpilot_core::kernels;
use evpilot_core::quant::Requant;
use evpilot_export::BlobBuilder;

/// Runs the Python peer `peers/<script>` with `args`, feeds it `stdin`, and returns its stdout lines.
/// Panics with the peer's stderr and a hint to run `bash .ci/setup` if it fails: peers are installed
/// by the set-up script, and a missing peer is a failed test, never a skipped one.
pub fn python_peer(script: &str, args: &[String], stdin: &str) -> Vec<String> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("peers").join(script);
    let mut child = Command::new("python3")
        .arg(&path)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start python3 for {script} (bash .ci/setup): {e}"));
    child.stdin.take().map(|mut s| s.write_all(stdin.as_bytes())).transpose().unwrap_or_else(|e| panic!("{e}"));
    let out = child.wait_with_output().unwrap_or_else(|e| panic!("{script}: {e}"));
    assert!(
        out.status.success(),
        "peer {script} failed (install peers with `bash .ci/setup`): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).lines().map(str::to_owned).collect()
}

/// Lower-case hex of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Bytes of the hex string `s` (panics on malformed input: test data only).
pub fn unhex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap_or_else(|e| panic!("{e}"))).collect()
}

/// The student's shape in miniature: an event branch (GAP of a feature map) and a vector branch
/// (FC of command + previous action), concatenated and fused by an FC into a 4-value action with
/// TFLite's tanh output quantisation (1/128, 0); events clipped at 5 and the vector normalised per
/// element (`(x − 0.1 i) · (1 + 0.5 i)`, clip 2). Returns the blob and the two weight matrices.
pub fn student_like() -> (Vec<u8>, Vec<i8>, Vec<i8>) {
    let mut b = BlobBuilder::new(2);
    let events = b.activation([2, 2, 3], 0.1, 0);
    let vector = b.activation([1, 1, 7], 0.05, 0);
    let pooled = b.activation([1, 1, 3], 0.1, 0);
    let vfeat = b.activation([1, 1, 5], 0.1, 0);
    let fused_in = b.activation([1, 1, 8], 0.1, 0);
    let action = b.activation([1, 1, 4], 1.0 / 128.0, 0);
    let q_gap = b.requant(&[Requant::from_real(1.0 / 4.0).unwrap_or_else(|e| panic!("{e:?}"))]);
    b.op(OpCode::GlobalAvgPool, (-128, 127), &[events, q_gap], pooled, [0; 8]);
    let w_v: Vec<i8> = (0..35).map(|i| (i % 7) as i8 - 3).collect();
    let (tw_v, tb_v) = (b.weights(&[5, 7], &w_v), b.bias(&[0; 5]));
    let tq_v = b.requant(&[Requant::from_real(0.05 * 0.02 / 0.1).unwrap_or_else(|e| panic!("{e:?}")); 5]);
    b.op(OpCode::FullyConnected, (0, 127), &[vector, tw_v, tb_v, tq_v], vfeat, [0; 8]);
    let half = Requant::from_real(1.0 / f64::from(1u32 << kernels::ADD_LEFT_SHIFT)).unwrap_or_else(|e| panic!("{e:?}"));
    let tq_c = b.requant(&[half, half]);
    b.op(OpCode::Concat, (-128, 127), &[pooled, vfeat, tq_c], fused_in, [0; 8]);
    let w_h: Vec<i8> = (0..32).map(|i| ((i * 5) % 11) as i8 - 5).collect();
    let (tw_h, tb_h) = (b.weights(&[4, 8], &w_h), b.bias(&[10, -10, 0, 5]));
    let tq_h = b.requant(&[Requant::from_real(0.1 * 0.02 / (1.0 / 128.0)).unwrap_or_else(|e| panic!("{e:?}")); 4]);
    b.op(OpCode::FullyConnected, (-128, 127), &[fused_in, tw_h, tb_h, tq_h], action, [0; 8]);
    b.normalise_input(events, &[(0.0, 1.0, 5.0)]);
    let norms: Vec<(f32, f32, f32)> = (0..7).map(|i| (0.1 * i as f32, 1.0 + 0.5 * i as f32, 2.0)).collect();
    b.normalise_input(vector, &norms);
    (b.finish(&[events, vector], action).unwrap_or_else(|e| panic!("{e:?}")), w_v, w_h)
}

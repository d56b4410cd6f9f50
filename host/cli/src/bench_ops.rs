//! `evpilot bench infer --per-op`: where a blob's step goes. Times every op of the interpreter
//! (through [`Blob::run_with`]'s hook, one clock read between ops) over many runs and prints the
//! slowest ops and the totals per kind of op.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{Result, anyhow};
use evpilot_core::blob::{Blob, OpCode};

/// How many of the slowest ops to list.
const TOP: usize = 10;

/// A short name of op `i`'s kernel, e.g. `depthwise 3x3/2`.
fn kind(blob: &Blob<'_>, i: usize) -> String {
    let Some(op) = blob.op(i) else { return "?".into() };
    let p = op.params;
    match op.code {
        OpCode::Conv2d => {
            let in_c = blob.tensor(op.inputs[0]).map_or(0, |t| t.dims[2]);
            let stride = if p[2] > 1 || p[3] > 1 { format!("/{}", p[2]) } else { String::new() };
            if p[7] == 1 {
                "pointwise".into()
            } else if p[6] > 1 && p[6] == in_c {
                format!("depthwise {}x{}{stride}", p[0], p[1])
            } else {
                format!("conv {}x{}{stride}", p[0], p[1])
            }
        }
        OpCode::FullyConnected => "fully connected".into(),
        OpCode::Add => "add".into(),
        OpCode::Mul => "mul".into(),
        OpCode::GlobalAvgPool => "global avg pool".into(),
        OpCode::Lut => "lut".into(),
        OpCode::Concat => "concat".into(),
        OpCode::Copy => "copy".into(),
    }
}

/// `h×w×c` of tensor `id`.
fn shape(blob: &Blob<'_>, id: u32) -> String {
    blob.tensor(id).map_or("?".into(), |t| format!("{}×{}×{}", t.dims[0], t.dims[1], t.dims[2]))
}

/// Runs `blob` `runs` times on `inputs` (after a few untimed runs) and prints the per-op profile.
pub fn print_profile(blob: &Blob<'_>, inputs: &[&[i8]], runs: usize) -> Result<()> {
    let n = blob.n_ops();
    let mut arena = vec![0i8; blob.arena_len];
    let out_len = blob.tensor(blob.output).map_or(0, |t| t.len as usize);
    let mut output = vec![0i8; out_len];
    let mut seconds = vec![0.0f64; n];
    for run in 0..runs + 5 {
        let mut last = Instant::now();
        blob.run_with(&mut arena, inputs, &mut output, |i| {
            let now = Instant::now();
            if i > 0 && run >= 5 {
                seconds[i - 1] += (now - last).as_secs_f64();
            }
            last = now;
        })
        .map_err(|e| anyhow!("blob: {e:?}"))?;
    }
    let total: f64 = seconds.iter().sum();
    let us = |s: f64| 1e6 * s / runs as f64;
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| seconds[b].total_cmp(&seconds[a]));
    println!("  per op ({runs} runs, {:.1} µs a run over {n} ops; the {TOP} slowest):", us(total));
    for &i in order.iter().take(TOP) {
        let op = blob.op(i).ok_or_else(|| anyhow!("op {i}"))?;
        println!(
            "    {:>7.1} µs {:>5.1} %  op {i:>3}  {:<17} {} -> {}",
            us(seconds[i]),
            100.0 * seconds[i] / total,
            kind(blob, i),
            shape(blob, op.inputs[0]),
            shape(blob, op.output)
        );
    }
    let mut by_kind: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for (i, &s) in seconds.iter().enumerate() {
        let k = kind(blob, i);
        let family = k.split(' ').next().unwrap_or("?").to_owned();
        let e = by_kind.entry(if k.starts_with("global") || k.starts_with("fully") { k } else { family }).or_default();
        e.0 += s;
        e.1 += 1;
    }
    let mut kinds: Vec<_> = by_kind.into_iter().collect();
    kinds.sort_by(|a, b| b.1.0.total_cmp(&a.1.0));
    let line: Vec<String> = kinds
        .iter()
        .map(|(k, (s, count))| format!("{k} ×{count} {:.1} µs ({:.0} %)", us(*s), 100.0 * s / total))
        .collect();
    println!("  by kind: {}", line.join(", "));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_golden_blob_profiles_with_every_op_named() {
        let bytes = include_bytes!("../../../firmware/core/tests/golden/tiny-student.evb");
        let blob = Blob::parse(bytes).unwrap();
        let kinds: Vec<String> = (0..blob.n_ops()).map(|i| kind(&blob, i)).collect();
        assert!(kinds.iter().all(|k| k != "?"));
        assert!(kinds.iter().any(|k| k == "pointwise") && kinds.iter().any(|k| k.starts_with("conv 3x3")));
        let inputs: Vec<Vec<i8>> =
            (0..blob.n_inputs).map(|k| vec![1; blob.tensor(blob.inputs[k]).unwrap().len as usize]).collect();
        let refs: Vec<&[i8]> = inputs.iter().map(Vec::as_slice).collect();
        print_profile(&blob, &refs, 3).unwrap();
    }
}

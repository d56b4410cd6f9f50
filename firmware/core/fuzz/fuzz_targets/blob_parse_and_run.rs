//! Any bytes: `Blob::parse` returns a typed error or a blob, never panics or reads out of bounds;
//! a blob that parses runs (and resets its state) over an arena of its declared size without
//! panicking. The corpus starts from the golden blob (`../tests/golden/tiny-student.evb`); for edits
//! that keep the CRC valid, the proptest in `tests/tests/blob.rs` recomputes it.
#![no_main]

use evpilot_core::blob::Blob;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let Ok(blob) = Blob::parse(bytes) else { return };
    let mut arena = vec![0i8; blob.arena_len];
    blob.reset_state(&mut arena);
    let inputs: Vec<Vec<i8>> = blob.inputs[..blob.n_inputs]
        .iter()
        .map(|&id| vec![1i8; blob.tensor(id).map_or(0, |t| t.len as usize)])
        .collect();
    let refs: Vec<&[i8]> = inputs.iter().map(Vec::as_slice).collect();
    let mut out = vec![0i8; blob.tensor(blob.output).map_or(0, |t| t.len as usize)];
    let _ = blob.run(&mut arena, &refs, &mut out);
    for k in 0..blob.n_inputs {
        let _ = blob.input_norm(k).apply(0, 1.0);
    }
});

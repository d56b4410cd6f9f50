//! The deployed policy step: event stack + command + previous action (+ optional state) → int8
//! inputs of the blob → action in [-1, 1]⁴ → collective thrust + body rates, with no allocation.
//!
//! **Input contract** (the trainer must build its float inputs the same way):
//! - input 0, the event stack: the HWC `u16` counts of [`crate::event_stack`] as real values;
//! - input 1, the vector: `[command velocity in the body frame (m/s) ×3, previous action ×4,
//!   optional state …]` as real values;
//! - each input goes through the blob's normalisation of that input ([`crate::blob::InputNorm`]:
//!   offset, gain, clip per element — the event clip and the trainer's observation normalisation),
//!   then is quantised with the tensor's scale and zero point (round half away from zero, saturate);
//! - output: the action as an int8 tensor whose real value is in [-1, 1] (tanh head, TFLite's fixed
//!   (1/128, 0)), mapped through [`ActionScaling`].
//!
//! Recurrent state (the ConvGRUs) lives in the arena between steps; [`Policy::reset`] starts a new
//! sequence.

use crate::action::{ActionScaling, CtbrCommand};
use crate::blob::{Blob, BlobError, Tensor};

/// Most values the vector input may hold.
pub const MAX_VECTOR: usize = 64;

/// Event counts below this are quantised through a table built once per policy.
const COUNT_TABLE: usize = 64;

/// Why a policy step failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyError {
    /// The blob does not have the policy's two inputs and four-value output.
    Shape,
    /// An input value is NaN or infinite.
    NonFinite,
    /// The interpreter failed.
    Blob(BlobError),
}

/// A loaded policy: the blob, the caller's arena and the quantisation of its inputs and output.
pub struct Policy<'a> {
    blob: Blob<'a>,
    arena: &'a mut [i8],
    events: Tensor,
    vector: Tensor,
    output: Tensor,
    scaling: ActionScaling,
    /// The event stack's one normalisation triple `(offset, gain, clip)`, when it has one, and the
    /// quantised values of the counts below [`COUNT_TABLE`] under it (built once, by the same function).
    event_clip: Option<((f32, f32, f32), [i8; COUNT_TABLE])>,
}

fn quantize(t: &Tensor, x: f32) -> i8 {
    let q = x / t.scale;
    let q = if q.is_nan() { 0.0 } else { q };
    // Round half away from zero, then saturate.
    let r = if q >= 0.0 { (q + 0.5) as i32 } else { (q - 0.5) as i32 };
    r.saturating_add(t.zero_point).clamp(-128, 127) as i8
}

/// `quantize` of event count `c` under the shared normalisation `(offset, gain, clip)`.
fn quantize_count(t: &Tensor, (offset, gain, clip): (f32, f32, f32), c: u16) -> i8 {
    quantize(t, ((f32::from(c) - offset) * gain).clamp(-clip, clip))
}

impl<'a> Policy<'a> {
    /// A policy over `blob` (two inputs: event stack, vector; a 4-value output) using `arena` (length
    /// `blob.arena_len`), with its recurrent state reset.
    pub fn new(blob: Blob<'a>, arena: &'a mut [i8], scaling: ActionScaling) -> Result<Self, PolicyError> {
        let (events, vector, output) =
            match (blob.tensor(blob.inputs[0]), blob.tensor(blob.inputs[1]), blob.tensor(blob.output)) {
                (Some(e), Some(v), Some(o)) if blob.n_inputs == 2 && o.len == 4 && v.len as usize <= MAX_VECTOR => {
                    (e, v, o)
                }
                _ => return Err(PolicyError::Shape),
            };
        if arena.len() != blob.arena_len {
            return Err(PolicyError::Blob(BlobError::Buffers));
        }
        blob.reset_state(arena);
        let event_clip = blob.input_norm(0).shared().map(|clip| {
            let table: [i8; COUNT_TABLE] = core::array::from_fn(|c| quantize_count(&events, clip, c as u16));
            (clip, table)
        });
        Ok(Self { blob, arena, events, vector, output, scaling, event_clip })
    }

    /// Starts a new sequence: every recurrent state back to zero.
    pub fn reset(&mut self) {
        self.blob.reset_state(self.arena);
    }

    /// Length of the vector input.
    pub fn vector_len(&self) -> usize {
        self.vector.len as usize
    }

    /// One step: `counts` (the event stack), `cmd_body_mps` and `prev_action` (and `state`, whose length
    /// must make up the vector input) → the action and its command. `events_q` is caller scratch of
    /// the event input's length.
    pub fn step(
        &mut self,
        counts: &[u16],
        events_q: &mut [i8],
        cmd_body_mps: [f32; 3],
        prev_action: [f32; 4],
        state: &[f32],
    ) -> Result<([f32; 4], CtbrCommand), PolicyError> {
        if counts.len() != self.events.len as usize || events_q.len() != counts.len() {
            return Err(PolicyError::Blob(BlobError::Buffers));
        }
        if 7 + state.len() != self.vector_len() {
            return Err(PolicyError::Shape);
        }
        match &self.event_clip {
            // The event clip: one triple for the whole stack; small counts through the table.
            Some((clip, table)) => {
                for (q, &c) in events_q.iter_mut().zip(counts) {
                    *q = table.get(usize::from(c)).copied().unwrap_or_else(|| quantize_count(&self.events, *clip, c));
                }
            }
            None => {
                let norm = self.blob.input_norm(0);
                for (i, (q, &c)) in events_q.iter_mut().zip(counts).enumerate() {
                    *q = quantize(&self.events, norm.apply(i, f32::from(c)));
                }
            }
        }
        let mut vec_q = [0i8; MAX_VECTOR];
        let values = cmd_body_mps.iter().chain(&prev_action).chain(state);
        let norm = self.blob.input_norm(1);
        for (i, (q, &x)) in vec_q.iter_mut().zip(values).enumerate() {
            if !x.is_finite() {
                return Err(PolicyError::NonFinite);
            }
            *q = quantize(&self.vector, norm.apply(i, x));
        }
        let mut out = [0i8; 4];
        let n = self.vector_len();
        self.blob.run(self.arena, &[events_q, &vec_q[..n]], &mut out).map_err(PolicyError::Blob)?;
        let o = &self.output;
        let action = out.map(|q| ((i32::from(q) - o.zero_point) as f32 * o.scale).clamp(-1.0, 1.0));
        let cmd = self.scaling.command(action).map_err(|_| PolicyError::NonFinite)?;
        Ok((action, cmd))
    }
}

//! Quantisation primitives of the exporter (TFLite / CMSIS-NN scheme, see `evpilot_core::quant`):
//! per-output-channel symmetric int8 weights, per-tensor affine int8 activations from calibration
//! ranges, int32 biases in the accumulator scale, BatchNorm folding, and 256-entry LUTs for
//! sigmoid / tanh / SiLU with the fixed output conventions.

use evpilot_core::quant::{QuantError, Requant};

/// Per-tensor affine quantisation of an activation: `real = (q − zero_point) · scale`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActQuant {
    /// Scale (> 0).
    pub scale: f32,
    /// Zero point in [-128, 127].
    pub zero_point: i32,
}

impl ActQuant {
    /// Quantisation covering the calibrated range `[lo, hi]` (widened to include 0, so that padding
    /// and ReLU zeros are exact).
    pub fn from_range(lo: f32, hi: f32) -> Self {
        let (lo, hi) = (lo.min(0.0), hi.max(0.0));
        let scale = ((hi - lo) / 255.0).max(1e-8);
        let zero_point = (-128.0 - lo / scale).round().clamp(-128.0, 127.0) as i32;
        Self { scale, zero_point }
    }

    /// `q` of a real value, saturating.
    pub fn quantize(&self, x: f32) -> i8 {
        ((x / self.scale).round() as i32 + self.zero_point).clamp(-128, 127) as i8
    }

    /// The real value of `q`.
    pub fn dequantize(&self, q: i8) -> f32 {
        (i32::from(q) - self.zero_point) as f32 * self.scale
    }
}

/// Int8 weights of `out_channels` rows (row-major `[out][...]`), symmetric per output channel:
/// `w_q = round(w / s_c)` in [-127, 127] with `s_c = max|w_c| / 127`. Returns the weights and scales.
pub fn quantize_weights_per_channel(w: &[f32], out_channels: usize) -> (Vec<i8>, Vec<f32>) {
    let per = w.len() / out_channels.max(1);
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(out_channels);
    for row in w.chunks(per.max(1)).take(out_channels) {
        let max = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let s = if max > 0.0 { max / 127.0 } else { 1.0 };
        scales.push(s);
        q.extend(row.iter().map(|v| (v / s).round().clamp(-127.0, 127.0) as i8));
    }
    (q, scales)
}

/// Int32 biases in the accumulator scale `s_in · s_w[c]`.
pub fn quantize_bias(b: &[f32], input_scale: f32, weight_scales: &[f32]) -> Vec<i32> {
    b.iter()
        .zip(weight_scales)
        .map(|(v, s)| (f64::from(*v) / (f64::from(input_scale) * f64::from(*s))).round() as i32)
        .collect()
}

/// The requantisation of real multiplier `m`; one below the core's smallest (2^-32, far under an
/// output step for any int32 accumulator) becomes 0 — a dead input (a calibrated range of only zeros)
/// feeding a live layer.
pub fn requant(m: f64) -> Result<Requant, QuantError> {
    if (0.0..f64::powi(2.0, -32)).contains(&m) {
        return Ok(Requant { multiplier: 0, shift: 0 });
    }
    Requant::from_real(m)
}

/// Requantisation multipliers `s_in · s_w[c] / s_out` per output channel.
pub fn requant_table(input_scale: f32, weight_scales: &[f32], output_scale: f32) -> Result<Vec<Requant>, QuantError> {
    weight_scales.iter().map(|s| requant(f64::from(input_scale) * f64::from(*s) / f64::from(output_scale))).collect()
}

/// Folds an inference-mode BatchNorm (`γ (x − μ)/√(σ² + ε) + β` per output channel) into the preceding
/// layer's weights `w` (row-major `[out][...]`) and bias `b`, in place.
pub fn fold_batchnorm(w: &mut [f32], b: &mut [f32], gamma: &[f32], beta: &[f32], mean: &[f32], var: &[f32], eps: f32) {
    let per = w.len() / b.len().max(1);
    for (c, row) in w.chunks_mut(per.max(1)).enumerate().take(b.len()) {
        let k = gamma[c] / (var[c] + eps).sqrt();
        row.iter_mut().for_each(|v| *v *= k);
        b[c] = (b[c] - mean[c]) * k + beta[c];
    }
}

/// An activation function tabulated for int8.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// `1 / (1 + e^−x)`, output quantisation fixed at (1/256, −128).
    Sigmoid,
    /// `tanh x`, output quantisation fixed at (1/128, 0).
    Tanh,
    /// `x · sigmoid(x)`, output quantisation from calibration.
    Silu,
    /// `1 − x` (a ConvGRU's `1 − z` from the sigmoid gate), output quantisation as sigmoid's.
    OneMinus,
}

impl Activation {
    /// The real function.
    pub fn eval(self, x: f32) -> f32 {
        let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
        match self {
            Self::Sigmoid => sig(x),
            Self::Tanh => x.tanh(),
            Self::Silu => x * sig(x),
            Self::OneMinus => 1.0 - x,
        }
    }

    /// The fixed output quantisation: TFLite's conventions for sigmoid (and `1 − x` of a gate) and
    /// tanh; `None` for SiLU, whose output is calibrated.
    pub fn fixed_output_quant(self) -> Option<ActQuant> {
        match self {
            Self::Sigmoid | Self::OneMinus => Some(ActQuant { scale: 1.0 / 256.0, zero_point: -128 }),
            Self::Tanh => Some(ActQuant { scale: 1.0 / 128.0, zero_point: 0 }),
            Self::Silu => None,
        }
    }

    /// The output quantisation: the fixed one, or `calibrated`.
    pub fn output_quant(self, calibrated: ActQuant) -> ActQuant {
        self.fixed_output_quant().unwrap_or(calibrated)
    }
}

/// The 256-entry table of `f` from input quantisation `input` to output quantisation `output`:
/// `lut[q + 128] = quantize_out(f(dequantize_in(q)))`, exact to the output rounding.
pub fn activation_lut(f: Activation, input: ActQuant, output: ActQuant) -> [i8; 256] {
    core::array::from_fn(|i| output.quantize(f.eval(input.dequantize((i as i32 - 128) as i8))))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn activation_ranges_include_zero_and_round_trip() {
        let q = ActQuant::from_range(-1.0, 3.0);
        assert_eq!(q.dequantize(q.quantize(0.0)), 0.0, "zero is exact");
        for x in [-1.0f32, -0.3, 0.7, 2.99] {
            assert!((q.dequantize(q.quantize(x)) - x).abs() <= 0.5 * q.scale + 1e-6);
        }
        let relu = ActQuant::from_range(0.0, 6.0);
        assert_eq!(relu.zero_point, -128);
    }

    #[test]
    fn weights_are_symmetric_per_channel() {
        let w = [0.5f32, -1.0, 0.25, 10.0, -2.0, 5.0];
        let (q, s) = quantize_weights_per_channel(&w, 2);
        assert_eq!(q, [64, -127, 32, 127, -25, 64]);
        assert!((s[0] - 1.0 / 127.0).abs() < 1e-9 && (s[1] - 10.0 / 127.0).abs() < 1e-7);
        let b = quantize_bias(&[0.1, -0.2], 0.05, &s);
        assert_eq!(b[0], (0.1f64 / (0.05 * f64::from(s[0]))).round() as i32);
        let rq = requant_table(0.05, &s, 0.1).unwrap();
        assert!((rq[1].to_real() - 0.05 * f64::from(s[1]) / 0.1).abs() < 1e-9);
    }

    #[test]
    fn batchnorm_folding_matches_applying_it() {
        let (mut w, mut b) = (vec![1.0f32, 2.0, -1.0, 0.5], vec![0.1f32, -0.3]);
        let (gamma, beta, mean, var) = ([1.5f32, 0.5], [0.2f32, -0.1], [0.3f32, -0.4], [4.0f32, 0.25]);
        let x = [0.7f32, -1.2];
        let layer = |w: &[f32], b: &[f32], c: usize| w[2 * c] * x[0] + w[2 * c + 1] * x[1] + b[c];
        let before: Vec<f32> =
            (0..2).map(|c| gamma[c] * (layer(&w, &b, c) - mean[c]) / (var[c] + 1e-5).sqrt() + beta[c]).collect();
        fold_batchnorm(&mut w, &mut b, &gamma, &beta, &mean, &var, 1e-5);
        for (c, want) in before.iter().enumerate() {
            assert!((layer(&w, &b, c) - want).abs() < 1e-5);
        }
    }

    #[test]
    fn luts_are_within_one_output_lsb_of_the_function() {
        let input = ActQuant::from_range(-8.0, 8.0);
        for f in [Activation::Sigmoid, Activation::Tanh, Activation::Silu] {
            let out = f.output_quant(ActQuant::from_range(-0.3, 8.0));
            let lut = activation_lut(f, input, out);
            for (i, &q) in lut.iter().enumerate() {
                let x = input.dequantize((i as i32 - 128) as i8);
                let got = out.dequantize(q);
                // The output format saturates (sigmoid's (1/256, −128) tops out at 255/256).
                let want = f.eval(x).clamp(out.dequantize(-128), out.dequantize(127));
                assert!((got - want).abs() <= 0.5 * out.scale + 1e-6, "{f:?} at {x}: {got} vs {want}");
            }
        }
        // Monotone where the function is.
        let lut = activation_lut(Activation::Tanh, input, Activation::Tanh.output_quant(input));
        assert!(lut.windows(2).all(|p| p[0] <= p[1]));
    }
}

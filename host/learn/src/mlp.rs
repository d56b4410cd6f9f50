//! Multilayer perceptrons: the spec the trainer and the exporter both walk, the tch module that trains
//! it, and a plain-Rust forward over the same weights for rollouts, evaluation and dataset generation
//! (no LibTorch call per environment step).
//!
//! Layer `k` is named `l{k}` with `weight` `[out, in]` (row-major) and `bias` `[out]`, as in PyTorch's
//! `nn.Linear`; hidden layers use ReLU, the output layer [`OutputActivation`].

use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn::{self, Module};

use crate::error::LearnError;

/// What follows the last layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputActivation {
    /// No activation (value heads).
    Identity,
    /// tanh, for actions normalised to [-1, 1].
    Tanh,
}

/// Shape of an MLP: `input → hidden[0] → … → output`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MlpSpec {
    /// Input width.
    pub input: usize,
    /// Hidden widths (ReLU after each).
    pub hidden: Vec<usize>,
    /// Output width.
    pub output: usize,
    /// Activation after the output layer.
    pub activation: OutputActivation,
}

impl MlpSpec {
    /// `(in, out)` of every layer in order.
    pub fn layer_dims(&self) -> Vec<(usize, usize)> {
        let widths: Vec<usize> = std::iter::once(self.input).chain(self.hidden.iter().copied()).collect();
        widths.iter().zip(widths.iter().skip(1).chain(std::iter::once(&self.output))).map(|(&i, &o)| (i, o)).collect()
    }

    /// Largest layer width (the scratch size of one plain-Rust forward).
    pub fn max_width(&self) -> usize {
        self.hidden.iter().copied().chain([self.input, self.output]).max().unwrap_or(0)
    }
}

/// The trainable tch module of an [`MlpSpec`].
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
    activation: OutputActivation,
}

impl Mlp {
    /// Creates the layers under `path` with orthogonal weights (gain √2 for hidden layers,
    /// `output_gain` for the last, as CleanRL's PPO) and zero biases.
    pub fn new(path: &nn::Path, spec: &MlpSpec, output_gain: f64) -> Self {
        let dims = spec.layer_dims();
        let last = dims.len() - 1;
        let layers = dims
            .iter()
            .enumerate()
            .map(|(k, &(i, o))| {
                let gain = if k == last { output_gain } else { std::f64::consts::SQRT_2 };
                let cfg = nn::LinearConfig {
                    ws_init: nn::Init::Orthogonal { gain },
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                };
                nn::linear(path / format!("l{k}"), i as i64, o as i64, cfg)
            })
            .collect();
        Self { layers, activation: spec.activation }
    }
}

impl Module for Mlp {
    /// `[batch, input] → [batch, output]`.
    fn forward(&self, xs: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut x = xs.shallow_clone();
        for (k, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x);
            if k < last {
                x = x.relu();
            }
        }
        match self.activation {
            OutputActivation::Identity => x,
            OutputActivation::Tanh => x.tanh(),
        }
    }
}

/// One dense layer for the plain-Rust forward.
#[derive(Clone, Debug, PartialEq)]
struct Dense {
    n_in: usize,
    n_out: usize,
    /// `[n_out, n_in]`, row-major.
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// The weights of an [`MlpSpec`] as plain vectors, with a forward pass that needs no LibTorch.
#[derive(Clone, Debug, PartialEq)]
pub struct MlpWeights {
    spec: MlpSpec,
    layers: Vec<Dense>,
}

impl MlpWeights {
    /// Builds the weights from named tensors: `tensor(name)` returns the flat data of
    /// `{prefix}.l{k}.weight` / `.bias`. Every shape is checked against `spec`.
    pub fn from_named(
        spec: &MlpSpec,
        prefix: &str,
        mut tensor: impl FnMut(&str) -> Result<Vec<f32>, LearnError>,
    ) -> Result<Self, LearnError> {
        let layers = spec
            .layer_dims()
            .into_iter()
            .enumerate()
            .map(|(k, (n_in, n_out))| {
                let mut get = |what: &str, len: usize| {
                    let name = format!("{prefix}.l{k}.{what}");
                    let data = tensor(&name)?;
                    if data.len() != len {
                        return Err(LearnError::Shape { name, expected: len, got: data.len() });
                    }
                    Ok(data)
                };
                Ok(Dense { n_in, n_out, weight: get("weight", n_in * n_out)?, bias: get("bias", n_out)? })
            })
            .collect::<Result<_, LearnError>>()?;
        Ok(Self { spec: spec.clone(), layers })
    }

    /// Copies the current weights of `vs` (variables `{prefix}.l{k}.weight` / `.bias`).
    pub fn from_var_store(spec: &MlpSpec, vs: &nn::VarStore, prefix: &str) -> Result<Self, LearnError> {
        let vars = vs.variables();
        Self::from_named(spec, prefix, |name| {
            let t = vars.get(name).ok_or_else(|| LearnError::MissingTensor(name.to_string()))?;
            Ok(tensor_to_vec(t))
        })
    }

    /// The spec.
    pub fn spec(&self) -> &MlpSpec {
        &self.spec
    }

    /// Forward of one sample: `x` (`input` values) → `out` (`output` values). `scratch` must hold
    /// `2 × max_width` values.
    pub fn forward(&self, x: &[f32], scratch: &mut [f32], out: &mut [f32]) {
        let w = self.spec.max_width();
        let (a, b) = scratch[..2 * w].split_at_mut(w);
        a[..x.len()].copy_from_slice(x);
        let (mut cur, mut next) = (a, b);
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            let input = &cur[..layer.n_in];
            for (o, (row, bias)) in layer.weight.chunks_exact(layer.n_in).zip(&layer.bias).enumerate() {
                let s = bias + dot(row, input);
                next[o] = if k < last { s.max(0.0) } else { s };
            }
            std::mem::swap(&mut cur, &mut next);
        }
        let y = &cur[..self.spec.output];
        match self.spec.activation {
            OutputActivation::Identity => out.copy_from_slice(y),
            OutputActivation::Tanh => out.iter_mut().zip(y).for_each(|(o, &v)| *o = v.tanh()),
        }
    }
}

/// Dot product in 8 independent accumulators, so the compiler vectorises it.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The data of a float tensor, flattened, as `f32`.
pub fn tensor_to_vec(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_device(tch::Device::Cpu).to_kind(tch::Kind::Float).contiguous();
    let n = t.numel();
    let mut v = vec![0.0f32; n];
    t.copy_data(&mut v, n);
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn plain_rust_forward_equals_tch() {
        let vs = nn::VarStore::new(Device::Cpu);
        for activation in [OutputActivation::Tanh, OutputActivation::Identity] {
            let spec = MlpSpec { input: 13, hidden: vec![17, 9], output: 4, activation };
            let prefix = format!("{activation:?}");
            let (mlp, x) = crate::with_torch_seed(3, || {
                (
                    Mlp::new(&(vs.root() / prefix.as_str()), &spec, 1.0),
                    Tensor::randn([5, 13], (Kind::Float, Device::Cpu)),
                )
            });
            let want = tensor_to_vec(&mlp.forward(&x));
            let w = MlpWeights::from_var_store(&spec, &vs, &prefix).unwrap();
            let xs = tensor_to_vec(&x);
            let mut scratch = vec![0.0; 2 * spec.max_width()];
            for r in 0..5 {
                let mut out = [0.0f32; 4];
                w.forward(&xs[r * 13..][..13], &mut scratch, &mut out);
                for (a, b) in out.iter().zip(&want[r * 4..][..4]) {
                    assert!((a - b).abs() < 1e-5, "{a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn shapes_are_checked() {
        let spec = MlpSpec { input: 3, hidden: vec![2], output: 1, activation: OutputActivation::Identity };
        let err = MlpWeights::from_named(&spec, "p", |_| Ok(vec![0.0; 5])).unwrap_err();
        assert!(matches!(err, LearnError::Shape { ref name, expected: 6, got: 5 } if name == "p.l0.weight"), "{err}");
    }
}

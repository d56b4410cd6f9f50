//! Adam (Kingma & Ba) over tch tensors with gradient-norm clipping. Written here rather than using
//! `tch::nn::Optimizer` because its moment estimates cannot be read or restored, and checkpoints must
//! resume training exactly.

use tch::{Kind, Tensor};

use crate::error::LearnError;

/// Adam state for a list of parameters.
#[derive(Debug)]
pub struct Adam {
    params: Vec<(String, Tensor)>,
    /// First moments of every parameter, flat, in `params` order (see `offsets`).
    m: Tensor,
    /// Second moments, laid out as `m`.
    v: Tensor,
    /// Start of each parameter in the flat moments, and the total length last.
    offsets: Vec<i64>,
    /// Number of steps taken.
    pub steps: i64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// Adam over `params` (name, trainable tensor) with the usual β = (0.9, 0.999), ε = 1e-8 (ε 1e-5
    /// as CleanRL's PPO when `ppo_eps`).
    pub fn new(mut params: Vec<(String, Tensor)>, eps: f64) -> Self {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let sizes = params.iter().scan(0i64, |end, (_, p)| {
            *end += p.numel() as i64;
            Some(*end)
        });
        let offsets: Vec<i64> = std::iter::once(0).chain(sizes).collect();
        let zeros = || match params.first() {
            Some((_, p)) => Tensor::zeros([offsets[params.len()]], (p.kind(), p.device())),
            None => Tensor::zeros([0], (Kind::Float, tch::Device::Cpu)),
        };
        let (m, v) = (zeros(), zeros());
        Self { params, m, v, offsets, steps: 0, beta1: 0.9, beta2: 0.999, eps }
    }

    /// Clears every gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// Scales the gradients so their global L2 norm is at most `max_norm`; returns the norm before,
    /// or, when a gradient holds NaN or ±inf, an error naming the first such parameter (in name
    /// order) and leaves the gradients as they are: the caller must not take the step.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> Result<f64, LearnError> {
        let (names, sums): (Vec<&str>, Vec<Tensor>) = tch::no_grad(|| {
            self.params
                .iter()
                .map(|(name, p)| (name.as_str(), p.grad()))
                .filter(|(_, g)| g.defined())
                .map(|(name, g)| (name, g.pow_tensor_scalar(2).sum(Kind::Double)))
                .unzip()
        });
        // One read for all of them, summed in parameter order.
        let sums = if sums.is_empty() {
            Vec::new()
        } else {
            Vec::<f64>::try_from(&Tensor::stack(&sums, 0)).expect("double sums read as f64")
        };
        if let Some(k) = sums.iter().position(|s| !s.is_finite()) {
            return Err(LearnError::NonFiniteGradient { step: self.steps + 1, param: names[k].to_owned() });
        }
        let norm = sums.iter().sum::<f64>().sqrt();
        if norm > max_norm {
            let scale = max_norm / (norm + 1e-6);
            tch::no_grad(|| {
                for (_, p) in &self.params {
                    let mut g = p.grad();
                    if g.defined() {
                        let _ = g.g_mul_scalar_(scale);
                    }
                }
            });
        }
        Ok(norm)
    }

    /// One Adam step with learning rate `lr` (bias-corrected); parameters without a gradient are
    /// left alone, moments included.
    ///
    /// The element-wise operations run once per run of consecutive parameters that have gradients,
    /// over their flat moments, rather than once per parameter: the same operations on every element,
    /// so the same bits, in a handful of LibTorch calls.
    pub fn step(&mut self, lr: f64) {
        self.steps += 1;
        let t = self.steps as i32;
        let (bc1, bc2) = (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t));
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self.params.iter().map(|(_, p)| p.grad()).collect();
            let mut first = 0;
            while first < grads.len() {
                // The run `first..end` of parameters with gradients (empty when `first` has none).
                let end = (first..grads.len()).find(|&i| !grads[i].defined()).unwrap_or(grads.len());
                if end > first {
                    let (start, len) = (self.offsets[first], self.offsets[end] - self.offsets[first]);
                    let flat: Vec<Tensor> = grads[first..end].iter().map(|g| g.reshape([-1])).collect();
                    let g = Tensor::cat(&flat, 0);
                    let mut m = self.m.narrow(0, start, len);
                    let mut v = self.v.narrow(0, start, len);
                    let _ = m.g_mul_scalar_(self.beta1).g_add_(&(&g * (1.0 - self.beta1)));
                    let _ = v.g_mul_scalar_(self.beta2).g_add_(&(&g * &g * (1.0 - self.beta2)));
                    let denom = (&v / bc2).sqrt() + self.eps;
                    let update = (&m / bc1) / denom * lr;
                    for i in first..end {
                        let (at, n) = (self.offsets[i] - start, self.offsets[i + 1] - self.offsets[i]);
                        let p = &mut self.params[i].1;
                        let _ = p.g_sub_(&update.narrow(0, at, n).view_(p.size()));
                    }
                }
                first = end + 1;
            }
        });
    }

    /// The moment tensors (views of the flat moments, shaped as their parameters) under checkpoint
    /// names `adam.m.<param>` and `adam.v.<param>`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let moments = [("m", &self.m), ("v", &self.v)];
        moments
            .into_iter()
            .flat_map(|(which, flat)| {
                self.params.iter().enumerate().map(move |(i, (name, p))| {
                    let n = self.offsets[i + 1] - self.offsets[i];
                    (format!("adam.{which}.{name}"), flat.narrow(0, self.offsets[i], n).view_(p.size()))
                })
            })
            .collect()
    }

    /// Restores the step count and the moments from `tensor(name)` (names as [`Adam::state`]).
    pub fn restore(
        &mut self,
        steps: i64,
        mut tensor: impl FnMut(&str) -> Result<Vec<f32>, crate::LearnError>,
    ) -> Result<(), crate::LearnError> {
        tch::no_grad(|| {
            for (name, mut t) in self.state() {
                let data = tensor(&name)?;
                if data.len() != t.numel() {
                    return Err(crate::LearnError::Shape { name, expected: t.numel(), got: data.len() });
                }
                t.copy_(&Tensor::from_slice(&data).reshape(t.size()));
            }
            Ok(())
        })?;
        self.steps = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Independent scalar Adam on f(x) = (x − 3)², checked step by step.
    #[test]
    fn matches_the_textbook_update() {
        let x = Tensor::from_slice(&[0.5f32]).set_requires_grad(true);
        let mut adam = Adam::new(vec![("x".into(), x.shallow_clone())], 1e-8);
        let (mut xr, mut m, mut v) = (0.5f64, 0.0f64, 0.0f64);
        for t in 1..=20 {
            adam.zero_grad();
            let loss = (&x - 3.0).pow_tensor_scalar(2).sum(Kind::Float);
            loss.backward();
            adam.step(0.1);
            let g = 2.0 * (xr - 3.0);
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            xr -= 0.1 * (m / (1.0 - 0.9f64.powi(t))) / ((v / (1.0 - 0.999f64.powi(t))).sqrt() + 1e-8);
            assert!((x.double_value(&[0]) - xr).abs() < 1e-5, "step {t}");
        }
    }

    /// A parameter that never gets a gradient, between two that do, splits the flat step in two
    /// runs: it and its moments stay as they were, and the others follow the scalar update, their
    /// moments read back under their own names.
    #[test]
    fn a_parameter_without_gradient_is_left_alone() {
        let a = Tensor::from_slice(&[0.5f32, -1.0]).set_requires_grad(true);
        let b = Tensor::from_slice(&[7.0f32]).set_requires_grad(true);
        let c = Tensor::from_slice(&[2.0f32]).set_requires_grad(true);
        let params = [("a", &a), ("b", &b), ("c", &c)].map(|(n, t)| (n.to_owned(), t.shallow_clone()));
        let mut adam = Adam::new(params.into(), 1e-8);
        let mut x = [0.5f64, -1.0, 2.0];
        let (mut m, mut v) = ([0.0f64; 3], [0.0f64; 3]);
        for t in 1..=10 {
            adam.zero_grad();
            // d/da Σ(a − 3)² = 2(a − 3); d/dc c² = 2c; b takes no part.
            ((&a - 3.0).pow_tensor_scalar(2).sum(Kind::Float) + (&c * &c).sum(Kind::Float)).backward();
            adam.step(0.05);
            for k in 0..3 {
                let g = if k < 2 { 2.0 * (x[k] - 3.0) } else { 2.0 * x[k] };
                m[k] = 0.9 * m[k] + 0.1 * g;
                v[k] = 0.999 * v[k] + 0.001 * g * g;
                x[k] -= 0.05 * (m[k] / (1.0 - 0.9f64.powi(t))) / ((v[k] / (1.0 - 0.999f64.powi(t))).sqrt() + 1e-8);
            }
        }
        assert!(!b.grad().defined());
        let got = [a.double_value(&[0]), a.double_value(&[1]), c.double_value(&[0])];
        for (g, r) in got.iter().zip(&x) {
            assert!((g - r).abs() < 1e-5, "{got:?} vs {x:?}");
        }
        assert_eq!(b.double_value(&[0]), 7.0);
        let state: Vec<(String, Vec<f64>)> = adam
            .state()
            .into_iter()
            .map(|(n, t)| (n, crate::mlp::tensor_to_vec(&t).into_iter().map(f64::from).collect()))
            .collect();
        let names: Vec<&str> = state.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["adam.m.a", "adam.m.b", "adam.m.c", "adam.v.a", "adam.v.b", "adam.v.c"]);
        let want = [&m[..2], &[0.0], &m[2..], &v[..2], &[0.0], &v[2..]];
        for ((name, got), want) in state.iter().zip(want) {
            let close =
                got.len() == want.len() && got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-4 * w.abs().max(1.0));
            assert!(close, "{name}: {got:?} vs {want:?}");
        }
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let a = Tensor::from_slice(&[1.0f32, 2.0]).set_requires_grad(true);
        let b = Tensor::from_slice(&[2.0f32]).set_requires_grad(true);
        let mut adam = Adam::new(vec![("a".into(), a.shallow_clone()), ("b".into(), b.shallow_clone())], 1e-8);
        // Gradients: d/da (3·Σa) = 3, d/db (4b) = 4 → norm sqrt(9 + 9 + 16).
        (a.sum(Kind::Float) * 3.0 + b.sum(Kind::Float) * 4.0).backward();
        let before = adam.clip_grad_norm(1.0).unwrap();
        assert!((before - 34f64.sqrt()).abs() < 1e-5);
        let after = adam.clip_grad_norm(1e9).unwrap();
        assert!((after - 1.0).abs() < 1e-4, "{after}");
    }

    #[test]
    fn a_non_finite_gradient_is_an_error_naming_its_parameter_and_leaves_the_gradients() {
        let a = Tensor::from_slice(&[1.0f32, 0.0]).set_requires_grad(true);
        let b = Tensor::from_slice(&[4.0f32]).set_requires_grad(true);
        let c = Tensor::from_slice(&[-1.0f32]).set_requires_grad(true);
        let named = [("a", &a), ("b", &b), ("c", &c)].map(|(n, t)| (n.to_owned(), t.shallow_clone()));
        let mut adam = Adam::new(named.into(), 1e-8);
        adam.steps = 6;
        // d/da Σ√a is 1/(2√a): +inf at a = 0; b's gradient is finite, c's (√ of a negative) NaN.
        (a.sqrt().sum(Kind::Float) + b.sqrt().sum(Kind::Float) + c.sqrt().sum(Kind::Float)).backward();
        let err = adam.clip_grad_norm(1.0).unwrap_err();
        assert!(matches!(&err, LearnError::NonFiniteGradient { step: 7, param } if param == "a"), "{err}");
        assert!(err.to_string().contains("`a`"), "{err}");
        assert_eq!(Vec::<f32>::try_from(&b.grad()).unwrap(), [0.25], "a finite gradient was scaled");
        assert!(Vec::<f32>::try_from(&c.grad()).unwrap()[0].is_nan());
    }
}

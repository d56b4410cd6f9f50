//! Adam (Kingma & Ba) over tch tensors with gradient-norm clipping. Written here rather than using
//! `tch::nn::Optimizer` because its moment estimates cannot be read or restored, and checkpoints must
//! resume training exactly.

use tch::{Kind, Tensor};

/// Adam state for a list of parameters.
#[derive(Debug)]
pub struct Adam {
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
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
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Self { params, m, v, steps: 0, beta1: 0.9, beta2: 0.999, eps }
    }

    /// Clears every gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// Scales the gradients so their global L2 norm is at most `max_norm`; returns the norm before.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        let total: f64 = tch::no_grad(|| {
            self.params
                .iter()
                .map(|(_, p)| p.grad())
                .filter(Tensor::defined)
                .map(|g| g.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[]))
                .sum()
        });
        let norm = total.sqrt();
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
        norm
    }

    /// One Adam step at learning rate `lr` with the current gradients.
    pub fn step(&mut self, lr: f64) {
        self.steps += 1;
        let t = self.steps as i32;
        let (bc1, bc2) = (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t));
        tch::no_grad(|| {
            for (((_, p), m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(self.beta1).g_add_(&(&g * (1.0 - self.beta1)));
                let _ = v.g_mul_scalar_(self.beta2).g_add_(&(&g * &g * (1.0 - self.beta2)));
                let denom = (&*v / bc2).sqrt() + self.eps;
                let update = (&*m / bc1) / denom * lr;
                let _ = p.g_sub_(&update);
            }
        });
    }

    /// Named state tensors (`adam.m.<param>`, `adam.v.<param>`) for a checkpoint.
    pub fn state(&self) -> Vec<(String, &Tensor)> {
        let names = self.params.iter().map(|(n, _)| n);
        names
            .clone()
            .zip(&self.m)
            .map(|(n, t)| (format!("adam.m.{n}"), t))
            .chain(names.zip(&self.v).map(|(n, t)| (format!("adam.v.{n}"), t)))
            .collect()
    }

    /// Restores the moments from `tensor(name)` (flat data) and the step count.
    pub fn restore(
        &mut self,
        steps: i64,
        mut tensor: impl FnMut(&str) -> Result<Vec<f32>, crate::LearnError>,
    ) -> Result<(), crate::LearnError> {
        tch::no_grad(|| {
            for (((name, p), m), v) in self.params.iter().zip(&mut self.m).zip(&mut self.v) {
                for (which, t) in [("m", &mut *m), ("v", &mut *v)] {
                    let key = format!("adam.{which}.{name}");
                    let data = tensor(&key)?;
                    if data.len() != t.numel() {
                        return Err(crate::LearnError::Shape { name: key, expected: t.numel(), got: data.len() });
                    }
                    t.copy_(&Tensor::from_slice(&data).reshape(p.size()));
                }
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

    #[test]
    fn clipping_bounds_the_global_norm() {
        let a = Tensor::from_slice(&[1.0f32, 2.0]).set_requires_grad(true);
        let b = Tensor::from_slice(&[2.0f32]).set_requires_grad(true);
        let mut adam = Adam::new(vec![("a".into(), a.shallow_clone()), ("b".into(), b.shallow_clone())], 1e-8);
        // Gradients: d/da (3·Σa) = 3, d/db (4b) = 4 → norm sqrt(9 + 9 + 16).
        (a.sum(Kind::Float) * 3.0 + b.sum(Kind::Float) * 4.0).backward();
        let before = adam.clip_grad_norm(1.0);
        assert!((before - 34f64.sqrt()).abs() < 1e-5);
        let after = adam.clip_grad_norm(1e9);
        assert!((after - 1.0).abs() < 1e-4, "{after}");
    }
}

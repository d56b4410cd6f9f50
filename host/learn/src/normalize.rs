//! Running mean and variance of observations (Chan et al.'s parallel update), used to normalise policy
//! inputs; saved with every checkpoint so a loaded policy sees the inputs it was trained on.

/// Per-dimension running statistics.
#[derive(Clone, Debug, PartialEq)]
pub struct RunningNorm {
    /// Mean per dimension.
    pub mean: Vec<f64>,
    /// Population variance per dimension.
    pub var: Vec<f64>,
    /// Number of samples seen (starts at a tiny value so the first update dominates).
    pub count: f64,
    /// Normalised values are clipped to ±`clip`.
    pub clip: f64,
}

impl RunningNorm {
    /// Statistics of `dim` values: mean 0, variance 1, nearly no weight.
    pub fn new(dim: usize, clip: f64) -> Self {
        Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4, clip }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Folds in a batch of rows (`rows.len()` a multiple of `dim`).
    pub fn update(&mut self, rows: &[f32]) {
        let d = self.dim();
        let n = (rows.len() / d) as f64;
        if n == 0.0 {
            return;
        }
        for j in 0..d {
            let col = rows.iter().skip(j).step_by(d).map(|&x| f64::from(x));
            let mean = col.clone().sum::<f64>() / n;
            let var = col.map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
            let delta = mean - self.mean[j];
            let total = self.count + n;
            self.mean[j] += delta * n / total;
            let m2 = self.var[j] * self.count + var * n + delta * delta * self.count * n / total;
            self.var[j] = m2 / total;
        }
        self.count += n;
    }

    /// Normalises `x` in place: `clip((x − mean) / sqrt(var + 1e-8))`.
    pub fn apply(&self, x: &mut [f32]) {
        for (v, (m, s2)) in x.iter_mut().zip(self.mean.iter().zip(&self.var)) {
            let z = (f64::from(*v) - m) / (s2 + 1e-8).sqrt();
            *v = z.clamp(-self.clip, self.clip) as f32;
        }
    }

    /// [`RunningNorm::apply`] on every `dim`-sized row of `rows`.
    pub fn apply_rows(&self, rows: &mut [f32]) {
        rows.chunks_exact_mut(self.dim()).for_each(|r| self.apply(r));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batched_updates_equal_the_statistics_of_all_samples() {
        let data: Vec<f32> =
            (0..300).map(|i| ((i * 37 % 101) as f32 * 0.3 - 7.0) * if i % 3 == 0 { 2.0 } else { 1.0 }).collect();
        let mut norm = RunningNorm::new(3, 10.0);
        norm.count = 0.0;
        for chunk in data.chunks(3 * 17) {
            norm.update(chunk);
        }
        for j in 0..3 {
            let col: Vec<f64> = data.iter().skip(j).step_by(3).map(|&x| f64::from(x)).collect();
            let mean = col.iter().sum::<f64>() / col.len() as f64;
            let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / col.len() as f64;
            assert!((norm.mean[j] - mean).abs() < 1e-9 && (norm.var[j] - var).abs() < 1e-9);
        }
        assert_eq!(norm.count, 100.0);
    }

    #[test]
    fn apply_standardises_and_clips() {
        let norm = RunningNorm { mean: vec![1.0, 0.0], var: vec![4.0, 1.0], count: 10.0, clip: 5.0 };
        let mut x = [3.0f32, 100.0];
        norm.apply(&mut x);
        assert!((x[0] - 1.0).abs() < 1e-6);
        assert_eq!(x[1], 5.0);
    }
}

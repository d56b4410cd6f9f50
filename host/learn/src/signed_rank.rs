//! The Wilcoxon signed-rank test on paired differences, exact: the p-value is the chance, under
//! the null hypothesis that each difference is as likely positive as negative, of a sum of
//! positive ranks at least as far from its mean as the one observed, computed from the full
//! distribution of the sum over all sign assignments of the observed ranks (tied magnitudes share
//! their mean rank, so the test is exact conditional on the ties; zero differences are dropped).

/// The outcome of [`wilcoxon_signed_rank`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SignedRank {
    /// Number of non-zero differences the test rests on.
    pub n: usize,
    /// Sum of the ranks of the positive differences (W⁺).
    pub w_plus: f64,
    /// Two-sided p-value: twice the smaller tail of W⁺ at the observed value, at most 1.
    pub p_two_sided: f64,
}

/// The exact Wilcoxon signed-rank test on `differences` (NaNs count as zero); `None` if none is
/// non-zero.
pub fn wilcoxon_signed_rank(differences: &[f64]) -> Option<SignedRank> {
    let mut d: Vec<f64> = differences.iter().copied().filter(|x| *x != 0.0 && !x.is_nan()).collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    // Twice each rank, so that the mean rank of a tie group (i + j) / 2 stays an integer.
    let mut ranks2 = vec![0usize; d.len()];
    let mut start = 0;
    while start < d.len() {
        let end = (start..d.len()).find(|&k| d[k].abs() != d[start].abs()).unwrap_or(d.len());
        // Ranks start + 1 … end (1-based) share their mean; twice it is start + 1 + end.
        ranks2[start..end].fill(start + 1 + end);
        start = end;
    }
    let observed2: usize = d.iter().zip(&ranks2).filter(|(x, _)| **x > 0.0).map(|(_, r)| r).sum();
    // prob[s]: the chance that twice W⁺ equals s, adding one rank's fair sign at a time.
    let total2: usize = ranks2.iter().sum();
    let mut prob = vec![0.0f64; total2 + 1];
    prob[0] = 1.0;
    let mut reach = 0;
    for &r in &ranks2 {
        reach += r;
        for s in (r..=reach).rev() {
            prob[s] = 0.5 * (prob[s] + prob[s - r]);
        }
        for p in &mut prob[..r.min(reach + 1)] {
            *p *= 0.5;
        }
    }
    let lower: f64 = prob[..=observed2].iter().sum();
    let upper: f64 = prob[observed2..].iter().sum();
    Some(SignedRank { n: d.len(), w_plus: observed2 as f64 / 2.0, p_two_sided: (2.0 * lower.min(upper)).min(1.0) })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The two-sided p-value by enumerating all 2ⁿ sign assignments of the ranks of `d` (no zeros),
    /// with mean ranks for ties computed independently of the test's own ranking.
    fn brute_force_p(d: &[f64]) -> f64 {
        let rank = |x: f64| {
            let below = d.iter().filter(|y| y.abs() < x.abs()).count();
            let tied = d.iter().filter(|y| y.abs() == x.abs()).count();
            below as f64 + (tied as f64 + 1.0) / 2.0
        };
        let ranks: Vec<f64> = d.iter().map(|&x| rank(x)).collect();
        let observed: f64 = d.iter().zip(&ranks).filter(|(x, _)| **x > 0.0).map(|(_, r)| r).sum();
        let n = d.len();
        let (mut lower, mut upper) = (0u64, 0u64);
        for mask in 0u64..1 << n {
            let w: f64 = (0..n).filter(|i| mask >> i & 1 == 1).map(|i| ranks[i]).sum();
            lower += u64::from(w <= observed + 1e-9);
            upper += u64::from(w >= observed - 1e-9);
        }
        (2.0 * lower.min(upper) as f64 / (1u64 << n) as f64).min(1.0)
    }

    #[test]
    fn darwins_paired_heights_match_the_published_exact_p() {
        // Darwin's cross- minus self-fertilised plant heights (eighths of an inch), the example of
        // scipy.stats.wilcoxon: statistic 24 (the smaller rank sum), exact p = 0.041259765625.
        let d = [6.0, 8.0, 14.0, 16.0, 23.0, 24.0, 28.0, 29.0, 41.0, -48.0, 49.0, 56.0, 60.0, -67.0, 75.0];
        let t = wilcoxon_signed_rank(&d).unwrap();
        assert_eq!(t.n, 15);
        assert_eq!(t.w_plus, 120.0 - 24.0);
        assert!((t.p_two_sided - 0.041_259_765_625).abs() < 1e-12, "{t:?}");
    }

    #[test]
    fn agrees_with_enumerating_every_sign_assignment() {
        let cases: [&[f64]; 6] = [
            &[1.0],
            &[-0.3, 0.1, 0.2],
            &[1.0, 1.0, -1.0, 2.0, 2.0, -2.0, 3.0, -3.0, 3.0, 4.0, 5.0, -5.0],
            &[0.12, -0.05, 0.31, 0.07, -0.22, 0.18, 0.09, 0.4, -0.01, 0.26, 0.14],
            &[-2.0, -2.0, -2.0, -1.0, -4.0, 3.0, -5.0, -6.0],
            &[0.5, 0.5, 0.5, 0.5],
        ];
        for d in cases {
            let t = wilcoxon_signed_rank(d).unwrap();
            let expected = brute_force_p(d);
            assert!((t.p_two_sided - expected).abs() < 1e-12, "{d:?}: {} vs {expected}", t.p_two_sided);
        }
    }

    #[test]
    fn zeros_are_dropped_and_flipping_every_sign_keeps_the_p_value() {
        let d = [0.0, 0.3, -0.1, 0.0, 0.25, 0.4, -0.05];
        let t = wilcoxon_signed_rank(&d).unwrap();
        assert_eq!(t.n, 5);
        let flipped: Vec<f64> = d.iter().map(|x| -x).collect();
        let f = wilcoxon_signed_rank(&flipped).unwrap();
        assert_eq!(f.p_two_sided, t.p_two_sided);
        assert_eq!(f.w_plus + t.w_plus, 15.0, "W⁺ + W⁻ = n (n + 1) / 2");
        assert_eq!(wilcoxon_signed_rank(&[0.0, 0.0]), None);
        assert_eq!(wilcoxon_signed_rank(&[]), None);
    }

    #[test]
    fn a_large_consistent_shift_is_significant_and_balanced_signs_are_not() {
        let shifted: Vec<f64> = (1..=200).map(|i| 0.01 * i as f64 + if i % 7 == 0 { -3.0 } else { 0.0 }).collect();
        assert!(wilcoxon_signed_rank(&shifted).unwrap().p_two_sided < 1e-6);
        let balanced: Vec<f64> =
            (1..=200).map(|i| if i % 2 == 0 { 0.01 * i as f64 } else { -0.01 * (i + 1) as f64 }).collect();
        assert!(wilcoxon_signed_rank(&balanced).unwrap().p_two_sided > 0.5);
    }
}

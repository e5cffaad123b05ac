//! Statistical outlier removal with the semantics of PCL's `StatisticalOutlierRemoval`:
//! each point's mean distance to its k nearest neighbours (itself excluded); over all
//! points the mean μ and the standard deviation σ of that value (σ with n − 1); a point is
//! an outlier when its value exceeds μ + std_mul · σ.

use glam::Vec3;
use rayon::prelude::*;

use crate::metrics::KdTree;

/// PCL's setMeanK and setStddevMulThresh.
#[derive(Clone, Debug)]
pub struct OutlierOptions {
    pub mean_k: usize,
    pub std_mul: f32,
}

impl Default for OutlierOptions {
    fn default() -> Self {
        Self {
            mean_k: 16,
            std_mul: 1.0,
        }
    }
}

/// What the filter decided.
pub struct OutlierResult {
    /// Indices of the points kept, ascending.
    pub kept: Vec<usize>,
    /// Mean kNN distance per input point.
    pub mean_distance: Vec<f64>,
    /// μ + std_mul · σ.
    pub threshold: f64,
}

/// The filter (see the module docs). Fewer than 2 points, or k = 0: everything is kept.
pub fn statistical_outlier_removal(points: &[Vec3], opts: &OutlierOptions) -> OutlierResult {
    let n = points.len();
    let k = opts.mean_k.min(n.saturating_sub(1));
    if n < 2 || k == 0 {
        return OutlierResult {
            kept: (0..n).collect(),
            mean_distance: vec![0.0; n],
            threshold: f64::INFINITY,
        };
    }
    let tree = KdTree::new(points);
    let mean_distance: Vec<f64> = points
        .par_iter()
        .map(|p| {
            // k + 1 nearest, the first being the point itself (PCL skips index 0).
            let d = tree.nearest_sq(*p, k + 1);
            d[1..].iter().map(|&d2| (d2 as f64).sqrt()).sum::<f64>() / k as f64
        })
        .collect();
    let sum: f64 = mean_distance.iter().sum();
    let sq: f64 = mean_distance.iter().map(|d| d * d).sum();
    let mean = sum / n as f64;
    let var = ((sq - sum * sum / n as f64) / (n as f64 - 1.0)).max(0.0);
    let threshold = mean + opts.std_mul as f64 * var.sqrt();
    let kept = (0..n).filter(|&i| mean_distance[i] <= threshold).collect();
    OutlierResult {
        kept,
        mean_distance,
        threshold,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_pcl_rule_on_a_hand_made_case() {
        // Five points on a line at x = 0, 1, 2, 3 and one far point at x = 10; k = 2.
        let pts: Vec<Vec3> = [0.0, 1.0, 2.0, 3.0, 10.0]
            .iter()
            .map(|&x| Vec3::new(x, 0.0, 0.0))
            .collect();
        let r = statistical_outlier_removal(
            &pts,
            &OutlierOptions {
                mean_k: 2,
                std_mul: 1.0,
            },
        );
        // Mean distances to the 2 nearest others, by hand:
        let expect = [1.5, 1.0, 1.0, 1.5, 7.5];
        for (a, b) in r.mean_distance.iter().zip(expect) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        // μ = 2.5, σ (n − 1) = √(Σ(d − μ)²/4) = √(41/4) = 3.2016; threshold 5.7016.
        let mu: f64 = 2.5;
        let sigma = ((1.0f64 + 2.25 + 2.25 + 1.0 + 25.0) / 4.0).sqrt();
        assert!((r.threshold - (mu + sigma)).abs() < 1e-6, "{}", r.threshold);
        assert_eq!(r.kept, vec![0, 1, 2, 3]);
        // With std_mul 2 (threshold 8.9) the far point stays.
        let r2 = statistical_outlier_removal(
            &pts,
            &OutlierOptions {
                mean_k: 2,
                std_mul: 2.0,
            },
        );
        assert_eq!(r2.kept.len(), 5);
    }

    #[test]
    fn matches_a_brute_force_reference_on_a_random_cloud() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut pts: Vec<Vec3> = (0..400)
            .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()))
            .collect();
        pts.extend((0..5).map(|i| Vec3::splat(3.0 + i as f32)));
        let opts = OutlierOptions {
            mean_k: 8,
            std_mul: 1.5,
        };
        let got = statistical_outlier_removal(&pts, &opts);
        // The obvious O(n²) version of PCL's rule.
        let mean_d: Vec<f64> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut d: Vec<f64> = pts
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, q)| (*q - *p).length() as f64)
                    .collect();
                d.sort_by(f64::total_cmp);
                d[..8].iter().sum::<f64>() / 8.0
            })
            .collect();
        let n = mean_d.len() as f64;
        let mu = mean_d.iter().sum::<f64>() / n;
        let sigma = (mean_d.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let kept: Vec<usize> = (0..pts.len())
            .filter(|&i| mean_d[i] <= mu + 1.5 * sigma)
            .collect();
        assert!((got.threshold - (mu + 1.5 * sigma)).abs() < 1e-5);
        assert_eq!(got.kept, kept);
        assert!(kept.iter().all(|&i| i < 400));
    }
}

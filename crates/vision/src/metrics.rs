//! Reconstruction metrics: Chamfer distance (the paper's eq. 13) and mask IoU; and the k-d
//! tree (kiddo) behind them and the outlier filter.

use std::num::NonZeroUsize;

use glam::Vec3;
use image::GrayImage;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// A k-d tree over points, for k-nearest-neighbour queries.
pub struct KdTree {
    tree: ImmutableKdTree<f32, 3>,
}

impl KdTree {
    /// # Panics
    /// On an empty point set (callers check).
    pub fn new(points: &[Vec3]) -> KdTree {
        let pts: Vec<[f32; 3]> = points.iter().map(|p| p.to_array()).collect();
        KdTree {
            tree: ImmutableKdTree::new_from_slice(&pts).expect("finite, non-empty points"),
        }
    }

    /// Squared distances to the k nearest points, ascending.
    pub fn nearest_sq(&self, p: Vec3, k: usize) -> Vec<f32> {
        let k = NonZeroUsize::new(k.max(1)).expect("k ≥ 1");
        self.tree
            .query(&p.to_array())
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| r.distance)
            .collect()
    }

    /// The index of the nearest point and its squared distance.
    pub fn nearest_one(&self, p: Vec3) -> (usize, f32) {
        let n = self
            .tree
            .query(&p.to_array())
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        (n.item as usize, n.distance)
    }

    /// Squared distance to the nearest point.
    pub fn nearest_one_sq(&self, p: Vec3) -> f32 {
        self.tree
            .query(&p.to_array())
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute()
            .distance
    }
}

/// Mean over `a` of the squared distance to the nearest point of `b`.
fn mean_nn_sq(a: &[Vec3], b: &KdTree) -> f64 {
    let d: Vec<f64> = a.par_iter().map(|p| b.nearest_one_sq(*p) as f64).collect();
    // Summed in order, so the result does not depend on the thread count.
    d.iter().sum::<f64>() / a.len() as f64
}

/// Chamfer distance as eq. 13: the mean squared nearest-neighbour distance from `a` to `b`
/// plus that from `b` to `a`, in m² (squared distances, each direction normalised by its
/// own point count, the two directions summed, not averaged). Empty input: infinity.
pub fn chamfer(a: &[Vec3], b: &[Vec3]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::INFINITY;
    }
    mean_nn_sq(a, &KdTree::new(b)) + mean_nn_sq(b, &KdTree::new(a))
}

/// Intersection over union of two masks (non-zero = in). Two empty masks: 1.
pub fn mask_iou(a: &GrayImage, b: &GrayImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let (mut inter, mut union) = (0u64, 0u64);
    for (p, q) in a.pixels().zip(b.pixels()) {
        let (x, y) = (p.0[0] > 0, q.0[0] > 0);
        inter += (x && y) as u64;
        union += (x || y) as u64;
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cloud(n: usize, seed: u64) -> Vec<Vec3> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()))
            .collect()
    }

    fn brute_nn_sq(p: Vec3, pts: &[Vec3], k: usize) -> Vec<f32> {
        let mut d: Vec<f32> = pts.iter().map(|q| (*q - p).length_squared()).collect();
        d.sort_by(f32::total_cmp);
        d.truncate(k);
        d
    }

    #[test]
    fn knn_matches_brute_force() {
        let pts = cloud(500, 1);
        let tree = KdTree::new(&pts);
        for q in cloud(50, 2) {
            let a = tree.nearest_sq(q, 7);
            let b = brute_nn_sq(q, &pts, 7);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn chamfer_matches_brute_force_and_eq_13() {
        let (a, b) = (cloud(200, 3), cloud(300, 4));
        let brute = |x: &[Vec3], y: &[Vec3]| {
            x.iter()
                .map(|p| brute_nn_sq(*p, y, 1)[0] as f64)
                .sum::<f64>()
                / x.len() as f64
        };
        let expect = brute(&a, &b) + brute(&b, &a);
        assert!((chamfer(&a, &b) - expect).abs() < 1e-9);
        assert_eq!(chamfer(&a, &a), 0.0);
        // A shift by d gives 2·d² between a cloud and itself moved.
        let s: Vec<Vec3> = a.iter().map(|p| *p + Vec3::new(10.0, 0.0, 0.0)).collect();
        let one = vec![Vec3::ZERO];
        let two = vec![Vec3::new(0.1, 0.0, 0.0)];
        assert!((chamfer(&one, &two) - 0.02).abs() < 1e-7);
        assert!(chamfer(&a, &s) > 100.0);
    }
}

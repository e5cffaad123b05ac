//! One frame through reconstruction and refinement, at a fixed particle count.
//!
//! MLS can drop points (fewer than 3 neighbours) and the outlier filter drops points, yet
//! every frame must keep N particles (the matching needs n = m). So the cloud is carved with
//! N + m sites, refined and filtered, and the N survivors that needed the least inflation
//! are kept; m starts at 0 and grows in proportion to the shortfall until N survive (at most
//! 10 rounds).

use glam::Vec3;

use crate::mls::{mls, MlsOptions};
use crate::outlier::{statistical_outlier_removal, OutlierOptions};
use crate::reconstruct::Candidates;

/// The refinement steps to run after carving.
#[derive(Clone, Debug, Default)]
pub struct Refine {
    pub mls: Option<MlsOptions>,
    pub outlier: Option<OutlierOptions>,
}

/// The refined cloud of one frame, or `None` when the candidates cannot supply `n`
/// survivors.
pub fn refine_to_count(c: &Candidates, n: usize, refine: &Refine) -> Option<Vec<Vec3>> {
    let mut total = n;
    for _ in 0..10 {
        let raw = c.take(total)?;
        let (pts, _) = refine_points(&raw, refine);
        if pts.len() >= n {
            // Survivors keep the carving order (least inflation first).
            return Some(pts[..n].to_vec());
        }
        // The filters remove a fraction of what they get: scale up by the survival rate.
        let rate = pts.len().max(1) as f64 / total as f64;
        total = ((n as f64 / rate).ceil() as usize + 1).max(total + 1);
    }
    None
}

/// MLS then outlier removal; returns the points and, per point, its index in `raw`
/// (ascending).
pub fn refine_points(raw: &[Vec3], refine: &Refine) -> (Vec<Vec3>, Vec<usize>) {
    let (mut pts, mut src): (Vec<Vec3>, Vec<usize>) = (raw.to_vec(), (0..raw.len()).collect());
    if let Some(o) = &refine.mls {
        let r = mls(&pts, o);
        src = r.source.iter().map(|&i| src[i]).collect();
        pts = r.points;
    }
    if let Some(o) = &refine.outlier {
        let r = statistical_outlier_removal(&pts, o);
        src = r.kept.iter().map(|&i| src[i]).collect();
        pts = r.kept.iter().map(|&i| pts[i]).collect();
    }
    (pts, src)
}

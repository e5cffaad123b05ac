//! One frame through reconstruction and refinement, at a fixed particle count.
//!
//! MLS can drop points (fewer than 3 neighbours) and the outlier filter drops points, yet
//! every frame must keep N particles (the matching needs n = m). So the cloud is carved with
//! N + m sites, refined and filtered, and the N survivors that needed the least inflation
//! are kept. m follows the filters' survival rate in the previous frame and grows in
//! proportion to any shortfall until N survive (at most 10 rounds).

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
/// survivors. `survival` carries the filters' survival rate from frame to frame (start with
/// 1.0): the first round then carves n / survival sites (2 % spare) and usually suffices.
pub fn refine_to_count(
    c: &Candidates,
    n: usize,
    refine: &Refine,
    survival: &mut f64,
) -> Option<Vec<Vec3>> {
    let filtering = refine.mls.is_some() || refine.outlier.is_some();
    let spare = if filtering { 1.02 } else { 1.0 };
    let mut total = ((n as f64 / survival.clamp(0.2, 1.0) * spare).ceil() as usize).max(n);
    for _ in 0..10 {
        let raw = c.take(total.min(c.sites.len()))?;
        let (pts, _) = refine_points(&raw, refine);
        *survival = pts.len().max(1) as f64 / raw.len() as f64;
        if pts.len() >= n {
            // Survivors keep the carving order (least inflation first).
            return Some(pts[..n].to_vec());
        }
        if raw.len() == c.sites.len() {
            return None;
        }
        // The filters remove a fraction of what they get: scale up by the survival rate.
        total = ((n as f64 / *survival * spare).ceil() as usize + 1).max(total + 1);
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

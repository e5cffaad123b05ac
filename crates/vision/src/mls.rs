//! Moving-least-squares refinement (§3.1, eq. 1), with the semantics of PCL's
//! `MovingLeastSquares` (`computeMLSSurface`, projection `SIMPLE`, no upsampling):
//!
//! 1. the neighbours of point p within the search radius (p included); a point with fewer
//!    than 3 is dropped;
//! 2. the plane through their (unweighted) centroid whose normal n is the covariance's
//!    eigenvector of smallest eigenvalue; p projected onto it gives the local origin m;
//! 3. with at least 6 neighbours (the coefficients of an order-2 polynomial), the height
//!    w(u, v) = Σ c_ij u^i v^j is fitted to the neighbours' heights above the plane with
//!    Gaussian weights exp(−|q − m|² / sqr_gauss_param) (PCL's default sqr_gauss_param is
//!    the search radius squared), solved by Cholesky;
//! 4. p moves to m + c_00 · n (fewer than 6 neighbours, or a singular fit: to m).
//!
//! The paper writes the weight as exp(−d²/2σ²); PCL's `sqr_gauss_param` plays the role of
//! 2σ². For a volume of particles, an interior point's neighbourhood is isotropic, its
//! PCA plane arbitrary, and on a lattice the projection leaves it (nearly) where it is; see
//! [`MlsOptions::surface_only`] for the choice between PCL's behaviour on every point and
//! moving only surface points.

use glam::Vec3;
use nalgebra::{Matrix3, SMatrix, SVector, SymmetricEigen, Vector3};
use rayon::prelude::*;
use rivulet_neighbors::CellList;

/// MLS settings.
#[derive(Clone, Debug)]
pub struct MlsOptions {
    /// PCL's setSearchRadius, metres.
    pub search_radius: f32,
    /// PCL's setSqrGaussParam; `None` = search_radius².
    pub sqr_gauss_param: Option<f32>,
    /// Fit the order-2 polynomial (PCL's setPolynomialOrder(2)); false = plane only (order 1).
    pub polynomial: bool,
    /// Move only points whose neighbour centroid lies off the point by more than this fraction
    /// of the search radius (surface points); interior points stay. `None` = every point, as
    /// PCL.
    pub surface_only: Option<f32>,
}

impl MlsOptions {
    /// Defaults for particles of radius r: search radius 3r (the 26-neighbourhood on a
    /// lattice of spacing 2r reaches 2√3 r ≈ 3.46r; 3r holds the 18 nearest).
    pub fn for_radius(r: f32) -> MlsOptions {
        MlsOptions {
            search_radius: 3.0 * r,
            sqr_gauss_param: None,
            polynomial: true,
            surface_only: None,
        }
    }
}

/// The refined cloud and which input point each output point came from.
pub struct MlsResult {
    pub points: Vec<Vec3>,
    /// `points[k]` came from input point `source[k]`.
    pub source: Vec<usize>,
}

/// Refines `points` (see the module docs).
pub fn mls(points: &[Vec3], opts: &MlsOptions) -> MlsResult {
    if points.is_empty() {
        return MlsResult {
            points: Vec::new(),
            source: Vec::new(),
        };
    }
    let r = opts.search_radius;
    let cells = CellList::new(points, r);
    let sqr_gauss = opts.sqr_gauss_param.unwrap_or(r * r) as f64;
    let out: Vec<Option<Vec3>> = points
        .par_iter()
        .map_init(Vec::new, |nn, &p| {
            nn.clear();
            cells.query(p, r, nn);
            project(points, nn, p, sqr_gauss, opts)
        })
        .collect();
    let mut res = MlsResult {
        points: Vec::with_capacity(points.len()),
        source: Vec::with_capacity(points.len()),
    };
    for (i, q) in out.into_iter().enumerate() {
        if let Some(q) = q {
            res.points.push(q);
            res.source.push(i);
        }
    }
    res
}

/// PCL's `computeMLSSurface` + `projectQueryPoint(SIMPLE)` for one point.
fn project(
    points: &[Vec3],
    nn: &[u32],
    p: Vec3,
    sqr_gauss: f64,
    opts: &MlsOptions,
) -> Option<Vec3> {
    if nn.len() < 3 {
        return None;
    }
    let q = Vector3::new(p.x as f64, p.y as f64, p.z as f64);
    let pt = |j: u32| {
        let v = points[j as usize];
        Vector3::new(v.x as f64, v.y as f64, v.z as f64)
    };
    let n = nn.len() as f64;
    let centroid = nn.iter().map(|&j| pt(j)).sum::<Vector3<f64>>() / n;
    if let Some(frac) = opts.surface_only {
        if (q - centroid).norm() < (frac * opts.search_radius) as f64 {
            return Some(p);
        }
    }
    let mut cov = Matrix3::zeros();
    for &j in nn {
        let d = pt(j) - centroid;
        cov += d * d.transpose();
    }
    cov /= n;
    let eig = SymmetricEigen::new(cov);
    let k = eig.eigenvalues.imin();
    let normal: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    if !normal.iter().all(|c| c.is_finite()) {
        return Some(p);
    }
    let mean = q - normal * (q - centroid).dot(&normal);
    let mut result = mean;
    if opts.polynomial && nn.len() >= 6 {
        // Darboux frame (any orthonormal u, v: the full order-2 fit is rotation invariant).
        let helper = if normal.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let v_axis = normal.cross(&helper).normalize();
        let u_axis = normal.cross(&v_axis);
        let mut a = SMatrix::<f64, 6, 6>::zeros();
        let mut b = SVector::<f64, 6>::zeros();
        for &j in nn {
            let d = pt(j) - mean;
            let w = (-d.dot(&d) / sqr_gauss).exp();
            let (u, v, f) = (d.dot(&u_axis), d.dot(&v_axis), d.dot(&normal));
            // PCL's term order: for ui in 0..=2, vi in 0..=2-ui: u^ui v^vi.
            let t = SVector::<f64, 6>::from([1.0, v, v * v, u, u * v, u * u]);
            a += t * t.transpose() * w;
            b += t * (w * f);
        }
        if let Some(ch) = a.cholesky() {
            let c = ch.solve(&b);
            if c[0].is_finite() {
                result = mean + normal * c[0];
            }
        }
    }
    Some(Vec3::new(result.x as f32, result.y as f32, result.z as f32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn noisy_sphere(n: usize, radius: f32, noise: f32, seed: u64) -> Vec<Vec3> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
        (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let rr = (1.0 - y * y).sqrt();
                let th = golden * i as f32;
                let dir = Vec3::new(rr * th.cos(), y, rr * th.sin());
                dir * (radius + noise * (rng.random::<f32>() * 2.0 - 1.0))
            })
            .collect()
    }

    fn mean_radial_error(p: &[Vec3], radius: f32) -> f32 {
        p.iter().map(|q| (q.length() - radius).abs()).sum::<f32>() / p.len() as f32
    }

    #[test]
    fn lowers_radial_error_on_a_noisy_sphere() {
        let pts = noisy_sphere(4000, 1.0, 0.02, 7);
        let before = mean_radial_error(&pts, 1.0);
        let res = mls(
            &pts,
            &MlsOptions {
                search_radius: 0.15,
                sqr_gauss_param: None,
                polynomial: true,
                surface_only: None,
            },
        );
        assert_eq!(res.points.len(), pts.len());
        let after = mean_radial_error(&res.points, 1.0);
        assert!(after < 0.5 * before, "before {before}, after {after}");
    }

    #[test]
    fn on_a_lattice_interior_points_stay_and_the_surface_layer_moves_in() {
        // A ball of radius 0.3 on a lattice of spacing 0.05 (r = 0.025), search radius 3r.
        let mut pts = Vec::new();
        for i in -7..=7 {
            for j in -7..=7 {
                for k in -7..=7 {
                    let p = Vec3::new(i as f32, j as f32, k as f32) * 0.05;
                    if p.length() <= 0.3 {
                        pts.push(p);
                    }
                }
            }
        }
        let res = mls(&pts, &MlsOptions::for_radius(0.025));
        assert_eq!(res.points.len(), pts.len());
        let (mut interior, mut surface, mut radial) = (Vec::new(), Vec::new(), 0.0);
        for (q, &i) in res.points.iter().zip(&res.source) {
            let moved = (*q - pts[i]).length();
            if pts[i].length() < 0.3 - 0.076 {
                interior.push(moved);
            } else {
                surface.push(moved);
                radial += q.length() - pts[i].length();
            }
        }
        // The surface layer is pulled inwards: the ball shrinks.
        assert!(radial < 0.0, "{radial}");
        // Interior neighbourhoods are symmetric: the fit leaves those points in place.
        assert!(interior.iter().all(|&d| d < 1e-5), "{interior:?}");
        // Surface points move, by a fraction of the spacing.
        let mean = surface.iter().sum::<f32>() / surface.len() as f32;
        assert!(mean > 0.002 && mean < 0.05, "{mean}");
    }

    #[test]
    fn isolated_points_are_dropped_and_planes_kept() {
        // A flat grid stays flat; a lone point far away is dropped (fewer than 3 neighbours).
        let mut pts: Vec<Vec3> = (0..100)
            .map(|i| Vec3::new((i % 10) as f32 * 0.05, 0.3, (i / 10) as f32 * 0.05))
            .collect();
        pts.push(Vec3::new(5.0, 5.0, 5.0));
        let res = mls(&pts, &MlsOptions::for_radius(0.025));
        assert_eq!(res.points.len(), 100);
        assert!(!res.source.contains(&100));
        assert!(res.points.iter().all(|p| (p.y - 0.3).abs() < 1e-4));
    }
}

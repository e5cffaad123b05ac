//! Masks (and optional depth) → a volumetric particle cloud at spacing 2r (§3.1).
//!
//! One view does not fix how deep a silhouette goes. The prior here is silhouette inflation:
//! with D the distance of a fluid pixel to the silhouette's edge and R the
//! largest D of its connected component, the half-thickness is h = √(D(2R − D)) pixels
//! (exact for a sphere seen as a disc), in metres h·z/f at depth z.
//!
//! * Without depth, the fluid is symmetric about a fronto-parallel mid-plane at planar
//!   depth `mid_depth` (by default the depth of the camera's look-at point): a point at depth
//!   z over pixel (u, v) is inside when |z − z_mid| ≤ s·h(u, v).
//! * With a depth map, the visible surface is known: the first particle centres lie r behind
//!   it, and a point is inside when 0 ≤ z − (front + r) ≤ 2s·h(u, v).
//! * With a mid-surface map (the learned reconstruction's prediction, [`crate::learned`]),
//!   the mid-plane varies per pixel: inside when |z − z_mid(u, v)| ≤ s·h(u, v).
//!
//! Candidate sites are the points of a world lattice of spacing 2r inside the container
//! (the container's support, when the scene is given), each with the inflation s it needs.
//! **Constant particle count:** every frame keeps exactly the N sites needing the least
//! inflation (ties broken by lattice order), which chooses s per frame so that the fluid's
//! volume N·(2r)³ is the same in every frame. N is the scene's fluid particle count when
//! the scene is given, otherwise the count of the first frame at s = 1 (the disc-exact
//! inflation).

use glam::Vec3;
use image::{GrayImage, Luma};
use imageproc::distance_transform::euclidean_squared_distance_transform;
use imageproc::region_labelling::{connected_components, Connectivity};
use rayon::prelude::*;

use crate::camera::View;
use crate::images::DepthMap;

/// Reconstruction settings.
#[derive(Clone, Debug)]
pub struct ReconstructOptions {
    /// Particle radius r; sites are spaced 2r.
    pub radius: f32,
    /// Planar depth of the fluid's mid-plane without depth maps.
    pub mid_depth: f32,
    /// Sites needing more inflation than this are never used.
    pub max_inflation: f32,
    /// The container's inside (particle centres stay r from its walls), if known.
    pub bounds: Option<(Vec3, Vec3)>,
}

/// The candidate sites of one frame, sorted by the inflation they need.
pub struct Candidates {
    pub sites: Vec<Vec3>,
    pub inflation: Vec<f32>,
}

impl Candidates {
    /// How many sites the disc-exact inflation s = 1 fills.
    pub fn natural_count(&self) -> usize {
        self.inflation.partition_point(|&s| s <= 1.0)
    }

    /// The `n` sites needing the least inflation; `None` when there are fewer.
    pub fn take(&self, n: usize) -> Option<Vec<Vec3>> {
        (n <= self.sites.len()).then(|| self.sites[..n].to_vec())
    }

    /// The inflation the `n`-th site needs (the frame's s).
    pub fn inflation_for(&self, n: usize) -> Option<f32> {
        n.checked_sub(1)
            .and_then(|k| self.inflation.get(k))
            .copied()
    }
}

/// A mask's connected components (8-connected) with each fluid pixel's distance D to the
/// silhouette's edge and each component's largest distance R: what silhouette inflation and
/// the learned reconstruction's features are made of.
pub struct Silhouette {
    /// Component label per pixel (0 = background, else 1-based), row-major.
    pub labels: Vec<u32>,
    /// D in pixels, row-major: the distance between pixel centres to the nearest background
    /// pixel, less half a pixel (the edge lies half a pixel beyond the last fluid pixel's
    /// centre); 0 off the mask.
    pub distance: Vec<f32>,
    /// R per component (index label − 1).
    pub radius: Vec<f32>,
}

impl Silhouette {
    pub fn of(mask: &GrayImage) -> Silhouette {
        let (w, h) = mask.dimensions();
        let inv = GrayImage::from_fn(w, h, |x, y| {
            Luma([if mask.get_pixel(x, y).0[0] > 0 {
                0
            } else {
                255
            }])
        });
        let d2 = euclidean_squared_distance_transform(&inv);
        let distance: Vec<f32> = d2
            .pixels()
            .map(|p| {
                if p.0[0] > 0.0 {
                    p.0[0].sqrt() as f32 - 0.5
                } else {
                    0.0
                }
            })
            .collect();
        let labels: Vec<u32> = connected_components(mask, Connectivity::Eight, Luma([0u8]))
            .pixels()
            .map(|l| l.0[0])
            .collect();
        let mut radius: Vec<f32> = Vec::new();
        for (i, &l) in labels.iter().enumerate() {
            let l = l as usize;
            if l > 0 {
                if radius.len() < l {
                    radius.resize(l, 0.0);
                }
                radius[l - 1] = radius[l - 1].max(distance[i]);
            }
        }
        Silhouette {
            labels,
            distance,
            radius,
        }
    }

    /// The half-thickness field h (pixels): √(D(2R − D)) per connected component, at least
    /// half a pixel on the mask, 0 off it.
    pub fn half_thickness(&self) -> Vec<f32> {
        self.labels
            .iter()
            .zip(&self.distance)
            .map(|(&l, &d)| {
                if l == 0 {
                    0.0
                } else {
                    let r = self.radius[l as usize - 1];
                    (d * (2.0 * r - d)).max(0.0).sqrt().max(0.5)
                }
            })
            .collect()
    }
}

/// The half-thickness field h (pixels) of a mask: √(D(2R − D)) per connected component.
pub fn inflation_field(mask: &GrayImage) -> Vec<f32> {
    Silhouette::of(mask).half_thickness()
}

/// What fixes how deep a silhouette lies (see the module doc). Maps must match the mask's
/// size; 0 in a map means unknown.
#[derive(Clone, Copy, Debug)]
pub enum DepthPrior<'a> {
    /// Symmetric about the fronto-parallel plane at `mid_depth`.
    MidPlane,
    /// The visible surface's depth (depth frames).
    Surface(&'a DepthMap),
    /// The per-pixel depth of the fluid's middle (the learned reconstruction); pixels where
    /// it is unknown use `mid_depth`.
    MidSurface(&'a DepthMap),
}

impl<'a> DepthPrior<'a> {
    /// [`DepthPrior::Surface`] when a depth map is given, else [`DepthPrior::MidPlane`].
    pub fn from_depth(depth: Option<&'a DepthMap>) -> Self {
        depth.map_or(DepthPrior::MidPlane, DepthPrior::Surface)
    }
}

/// The candidate sites of one frame. `depth`, when given, must match the mask's size.
pub fn candidates(
    view: &View,
    mask: &GrayImage,
    depth: Option<&DepthMap>,
    opts: &ReconstructOptions,
) -> Candidates {
    candidates_with(view, mask, DepthPrior::from_depth(depth), opts)
}

/// [`candidates`] under any [`DepthPrior`].
pub fn candidates_with(
    view: &View,
    mask: &GrayImage,
    prior: DepthPrior,
    opts: &ReconstructOptions,
) -> Candidates {
    let (w, h) = mask.dimensions();
    let field = inflation_field(mask);
    let (depth, mid) = match prior {
        DepthPrior::MidPlane => (None, None),
        DepthPrior::Surface(d) => (Some(trusted_depth(view, mask, d)), None),
        DepthPrior::MidSurface(m) => (None, Some(m)),
    };
    let depth = depth.as_ref();
    let r = opts.radius;
    let spacing = 2.0 * r;
    let smax = opts.max_inflation;
    // The pixel box and depth range the fluid can occupy.
    let (mut x0, mut x1, mut y0, mut y1) = (u32::MAX, 0, u32::MAX, 0);
    let (mut zlo, mut zhi) = (f32::INFINITY, f32::NEG_INFINITY);
    let mut hmax = 0.0f32;
    for y in 0..h {
        for x in 0..w {
            if mask.get_pixel(x, y).0[0] == 0 {
                continue;
            }
            let z = match depth {
                Some(d) => {
                    let z = d.at(x, y);
                    if z <= 0.0 {
                        continue;
                    }
                    z
                }
                None => mid_at(mid, opts, x, y),
            };
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
            zlo = zlo.min(z);
            zhi = zhi.max(z);
            hmax = hmax.max(field[(y * w + x) as usize]);
        }
    }
    let mut out = Candidates {
        sites: Vec::new(),
        inflation: Vec::new(),
    };
    if x0 > x1 {
        return out;
    }
    let reach = |z: f32| smax * hmax * z / view.focal;
    let (znear, zfar) = match depth {
        Some(_) => (zlo, zhi + r + 2.0 * reach(zhi)),
        None => ((zlo - reach(zlo)).max(1e-3), zhi + reach(zhi)),
    };
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = Vec3::splat(f32::NEG_INFINITY);
    for (u, v) in [
        (x0 as f32, y0 as f32),
        (x1 as f32 + 1.0, y0 as f32),
        (x0 as f32, y1 as f32 + 1.0),
        (x1 as f32 + 1.0, y1 as f32 + 1.0),
    ] {
        for z in [znear, zfar] {
            let p = view.unproject(u, v, z);
            lo = lo.min(p);
            hi = hi.max(p);
        }
    }
    if let Some((bmin, bmax)) = opts.bounds {
        lo = lo.max(bmin + Vec3::splat(r));
        hi = hi.min(bmax - Vec3::splat(r));
    }
    if lo.cmpgt(hi).any() {
        return out;
    }
    // World lattice: sites at (k + ½)·2r.
    let k0 = (lo / spacing - 0.5).ceil();
    let k1 = (hi / spacing - 0.5).floor();
    // Slices of constant z in parallel, concatenated in order.
    let nz = (k1.z - k0.z + 1.0).max(0.0) as usize;
    let mut found: Vec<(f32, Vec3)> = (0..nz)
        .into_par_iter()
        .flat_map_iter(|iz| {
            let kz = k0.z + iz as f32;
            let mut slice = Vec::new();
            let mut ky = k0.y;
            while ky <= k1.y {
                let mut kx = k0.x;
                while kx <= k1.x {
                    let p = (Vec3::new(kx, ky, kz) + 0.5) * spacing;
                    if let Some(s) = site_inflation(view, mask, &field, (depth, mid), opts, p) {
                        if s <= smax {
                            slice.push((s, p));
                        }
                    }
                    kx += 1.0;
                }
                ky += 1.0;
            }
            slice
        })
        .collect();
    // Stable: equal inflation keeps lattice order, so the result is deterministic.
    found.sort_by(|a, b| a.0.total_cmp(&b.0));
    out.sites = found.iter().map(|f| f.1).collect();
    out.inflation = found.iter().map(|f| f.0).collect();
    out
}

/// The depth map with mask pixels that see far past the fluid cleared (set to 0, "unknown"):
/// a segmented mask a pixel wider than the fluid sees the wall behind it, and sites there
/// would need no inflation at all. Trusted depths lie within E of the median fluid depth, E
/// being the silhouette's larger extent (width or height) in metres: a body is assumed no
/// deeper than it is wide or tall.
fn trusted_depth(view: &View, mask: &GrayImage, d: &DepthMap) -> DepthMap {
    let mut zs: Vec<f32> = Vec::new();
    let (mut x0, mut x1, mut y0, mut y1) = (u32::MAX, 0, u32::MAX, 0);
    for (x, y, p) in mask.enumerate_pixels() {
        let z = d.at(x, y);
        if p.0[0] > 0 && z > 0.0 {
            zs.push(z);
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
    }
    let mut out = d.clone();
    if zs.is_empty() {
        return out;
    }
    let mid = zs.len() / 2;
    let median = *zs.select_nth_unstable_by(mid, f32::total_cmp).1;
    let extent_px = (x1 - x0 + 1).max(y1 - y0 + 1) as f32;
    let limit = median + extent_px * median / view.focal;
    for (i, p) in mask.pixels().enumerate() {
        if p.0[0] > 0 && out.z[i] > limit {
            out.z[i] = 0.0;
        }
    }
    out
}

/// The mid-plane's depth at pixel (x, y): the map's where it is known, else `mid_depth`.
fn mid_at(mid: Option<&DepthMap>, opts: &ReconstructOptions, x: u32, y: u32) -> f32 {
    match mid.map(|m| m.at(x, y)) {
        Some(z) if z > 0.0 => z,
        _ => opts.mid_depth,
    }
}

/// The inflation s a lattice site needs to be inside, or `None` if no s puts it inside.
fn site_inflation(
    view: &View,
    mask: &GrayImage,
    field: &[f32],
    (depth, mid): (Option<&DepthMap>, Option<&DepthMap>),
    opts: &ReconstructOptions,
    p: Vec3,
) -> Option<f32> {
    let (u, v, z) = view.project(p)?;
    if u < 0.0 || v < 0.0 {
        return None;
    }
    let (x, y) = (u as u32, v as u32);
    if x >= mask.width() || y >= mask.height() || mask.get_pixel(x, y).0[0] == 0 {
        return None;
    }
    let hm = field[(y * mask.width() + x) as usize] * z / view.focal;
    match depth {
        None => Some((z - mid_at(mid, opts, x, y)).abs() / hm),
        Some(d) => {
            let front = d.at(x, y);
            if front <= 0.0 || z < front {
                return None;
            }
            Some((z - front - opts.radius).max(0.0) / (2.0 * hm))
        }
    }
}

/// The static boundary from background points (the paper's §3.1, without a scene): the
/// background pixels of every frame with a depth, back-projected every `stride` pixels and
/// binned in cells of `cell` metres; a cell seen in at least half of the frames is static,
/// and its points' mean is one boundary point.
pub fn aggregate_background(
    view: &View,
    frames: &[(&GrayImage, &DepthMap)],
    stride: u32,
    cell: f32,
) -> Vec<Vec3> {
    use std::collections::{BTreeMap, BTreeSet};
    // Cell → (sum of points, point count, frames that saw it).
    let mut cells: BTreeMap<[i64; 3], (Vec3, u32, usize)> = BTreeMap::new();
    let step = stride.max(1) as usize;
    for (mask, depth) in frames {
        let mut this: BTreeSet<[i64; 3]> = BTreeSet::new();
        for y in (0..mask.height()).step_by(step) {
            for x in (0..mask.width()).step_by(step) {
                let z = depth.at(x, y);
                if mask.get_pixel(x, y).0[0] > 0 || z <= 0.0 {
                    continue;
                }
                let p = view.unproject(x as f32 + 0.5, y as f32 + 0.5, z);
                let key = (p / cell).floor().as_i64vec3().to_array();
                let e = cells.entry(key).or_insert((Vec3::ZERO, 0, 0));
                e.0 += p;
                e.1 += 1;
                if this.insert(key) {
                    e.2 += 1;
                }
            }
        }
    }
    let need = frames.len().div_ceil(2);
    cells
        .values()
        .filter(|(_, _, seen)| *seen >= need)
        .map(|(s, n, _)| *s / *n as f32)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::Backdrop;
    use crate::Camera;

    fn camera() -> Camera {
        crate::camera::test_camera(160, 120)
    }

    fn ball(radius: f32, spacing: f32) -> Vec<[f32; 3]> {
        let n = (radius / spacing).ceil() as i32;
        let mut out = Vec::new();
        for i in -n..=n {
            for j in -n..=n {
                for k in -n..=n {
                    let p = Vec3::new(i as f32, j as f32, k as f32) * spacing;
                    if p.length() <= radius {
                        out.push(p.to_array());
                    }
                }
            }
        }
        out
    }

    #[test]
    fn inflation_of_a_disc_is_a_hemisphere() {
        let mask = GrayImage::from_fn(41, 41, |x, y| {
            let (dx, dy) = (x as f32 - 20.0, y as f32 - 20.0);
            Luma([if dx * dx + dy * dy <= 15.0 * 15.0 {
                255
            } else {
                0
            }])
        });
        let f = inflation_field(&mask);
        let centre = f[20 * 41 + 20];
        assert!((centre - 15.5).abs() < 1.0, "{centre}");
        assert_eq!(f[0], 0.0);
    }

    #[test]
    fn sphere_from_its_silhouette_keeps_count_and_shape() {
        let view = camera().view();
        let truth = ball(0.3, 0.05);
        let frame = Backdrop::new(view, &[], -10.0).render(&truth, 1.5 * 0.025);
        let opts = ReconstructOptions {
            radius: 0.025,
            mid_depth: 3.0,
            max_inflation: 3.0,
            bounds: None,
        };
        let c = candidates(&view, &frame.mask, None, &opts);
        let pts = c.take(truth.len()).unwrap();
        assert_eq!(pts.len(), truth.len());
        let t: Vec<Vec3> = truth.iter().map(|p| Vec3::from(*p)).collect();
        // Within one spacing: the RMS nearest-neighbour distance of each direction of eq. 13
        // below 2r, i.e. CD < 2·(2r)². (Two lattices offset by half a cell already give
        // CD = 6r² = 0.00375 m² here.)
        let cd = crate::metrics::chamfer(&pts, &t);
        assert!(cd < 2.0 * 0.05f64.powi(2), "CD {cd}");
        // The inflation that gives the right volume is close to the disc-exact 1.
        let s = c.inflation_for(truth.len()).unwrap();
        assert!((0.7..1.4).contains(&s), "{s}");
    }

    #[test]
    fn depth_of_the_wall_behind_a_wide_mask_is_not_trusted() {
        use crate::render::Solid;
        use rivulet_geometry::TriMesh;
        let view = camera().view();
        let truth = ball(0.3, 0.05);
        let walls = TriMesh::box_mesh(Vec3::splat(-1.5), Vec3::splat(1.5)).flipped();
        let solids = [Solid {
            mesh: &walls,
            container: true,
        }];
        let frame = Backdrop::new(view, &solids, -1.5).render(&truth, 1.5 * 0.025);
        // A segmentation 3 pixels too wide: its rim sees the back wall, 4 m further.
        let wide = imageproc::morphology::dilate(
            &frame.mask,
            imageproc::distance_transform::Norm::LInf,
            3,
        );
        let opts = ReconstructOptions {
            radius: 0.025,
            mid_depth: 3.0,
            max_inflation: 3.0,
            // Without the container's support nothing else keeps sites off the wall.
            bounds: None,
        };
        let pts = candidates(&view, &wide, Some(&frame.depth), &opts)
            .take(truth.len())
            .unwrap();
        let far = pts.iter().filter(|p| p.length() > 0.5).count();
        assert_eq!(far, 0, "{far} particles placed away from the ball");
    }
}

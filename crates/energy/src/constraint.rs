//! The constraints at candidate positions p = x + Y: the PBD density constraint (eq. 5–6)
//! and the boundary non-penetration constraint, their energies and exact gradients.

use glam::Vec3;
use rayon::prelude::*;
use rivulet_neighbors::{CellList, NeighborLists};
use rivulet_sph::{boundary_volumes, kernel::CubicSpline};

use crate::kernel::{DensityKernelFn, PairLanes, Poly6, SpikyGrad, LANES};
use crate::{DensityKernel, EnergyError, JacobiGradient, SolverConfig};

/// Static boundary particles: positions, unit normals pointing into the fluid, and
/// Akinci et al. 2012 volumes.
#[derive(Clone, Debug)]
pub struct BoundarySet {
    positions: Vec<Vec3>,
    normals: Vec<Vec3>,
    volumes: Vec<f32>,
    cells: Option<CellList>,
    scale: f32,
}

impl BoundarySet {
    /// Checks the particles and computes their volumes and cell list for `config`.
    pub fn new(
        positions: &[Vec3],
        normals: &[Vec3],
        config: &SolverConfig,
    ) -> Result<Self, EnergyError> {
        config.validate()?;
        if normals.len() != positions.len() {
            return Err(EnergyError::Length {
                what: "boundary normals",
                got: normals.len(),
                expected: positions.len(),
                per: "boundary particle",
            });
        }
        check_finite("boundary positions", positions)?;
        check_finite("boundary normals", normals)?;
        if let Some((index, n)) = normals
            .iter()
            .enumerate()
            .find(|(_, n)| (n.length() - 1.0).abs() > 1e-3)
        {
            return Err(EnergyError::BadNormal {
                index,
                length: n.length(),
            });
        }
        // Akinci volumes V_b = 1/Σ_k W_bk, with rivulet-sph's cubic spline of the same
        // support (a volume is a property of the sampling; poly6 gives ~14 % more).
        let Some((_, akinci)) =
            boundary_volumes(positions, &CubicSpline::new(config.kernel_radius))
        else {
            return Ok(Self::empty());
        };
        let cells = CellList::new(positions, search_radius(config));
        let scale = match config.density_kernel {
            DensityKernel::Poly6 => {
                rest_boundary_scale(config, positions, normals, &akinci, &cells)
            }
            // The reference solver's volumes, as they are.
            DensityKernel::CubicSpline => 1.0,
        };
        let volumes = akinci.iter().map(|v| v * scale).collect();
        Ok(Self {
            positions: positions.to_vec(),
            normals: normals.to_vec(),
            volumes,
            cells: Some(cells),
            scale,
        })
    }

    /// No boundary.
    pub fn empty() -> Self {
        Self {
            positions: Vec::new(),
            normals: Vec::new(),
            volumes: Vec::new(),
            cells: None,
            scale: 1.0,
        }
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    pub fn positions(&self) -> &[Vec3] {
        &self.positions
    }

    pub fn normals(&self) -> &[Vec3] {
        &self.normals
    }

    /// The volume of each boundary particle in the density (m³): its Akinci volume times
    /// [`BoundarySet::rest_scale`].
    pub fn volumes(&self) -> &[f32] {
        &self.volumes
    }

    /// The factor on the Akinci volumes that puts a fluid particle 2r in front of a flat
    /// wall, in a lattice of spacing 2r, at rest density (poly6); 1 for the cubic spline,
    /// which keeps the reference solver's volumes.
    pub fn rest_scale(&self) -> f32 {
        self.scale
    }
}

pub(crate) fn check_finite(what: &'static str, v: &[Vec3]) -> Result<(), EnergyError> {
    match v.iter().position(|p| !p.is_finite()) {
        None => Ok(()),
        Some(index) => Err(EnergyError::NonFinite {
            what,
            index,
            value: format!("{}", v[index]),
        }),
    }
}

/// Verlet skin: neighbour lists are built at h + skin and reused until some particle has
/// moved skin/2, so the lists stay exact (every pair closer than h is listed) across
/// iterations, as PBF searches once per step.
fn skin(config: &SolverConfig) -> f32 {
    config.skin
}

fn search_radius(config: &SolverConfig) -> f32 {
    config.kernel_radius.max(config.boundary_search) + skin(config)
}

/// The density constraint of eq. 5–6: C_i = ρ_i/ρ0 − 1 with
/// ρ_i/ρ0 = V_f·Σ_j W(p_i − p_j) + Σ_b V_b·W(p_i − b) (j over fluid, self included; b over
/// boundary), W = poly6 or the cubic spline ([`DensityKernel`]).
///
/// Rest normalisation, poly6: V_f = 1/Σ_lattice W, the sum over a cubic lattice of spacing
/// 2r around a particle (itself included), so that a particle inside a lattice at spacing
/// 2r has C = 0 exactly, as PBF implementations calibrate ρ0 to the initial sampling. (For
/// poly6 at h = 4r this V_f is 1.0 % below (2r)³.) Cubic spline: V_f = (2r)³, as the
/// reference solver (and SPlisHSPlasH) sets the particle mass to ρ0·(2r)³.
#[derive(Clone, Copy, Debug)]
pub struct DensityConstraint {
    pub(crate) kernel: DensityKernelFn,
    pub(crate) spiky: SpikyGrad,
    pub(crate) fluid_volume: f32,
    pub(crate) unilateral: bool,
}

impl DensityConstraint {
    /// The constraint for `config`'s kernel, radii and sidedness (the config is validated).
    pub fn new(config: &SolverConfig) -> Result<Self, EnergyError> {
        config.validate()?;
        let fluid_volume = match config.density_kernel {
            DensityKernel::Poly6 => {
                (1.0 / rest_lattice_sum(config.particle_radius, config.kernel_radius)) as f32
            }
            DensityKernel::CubicSpline => (2.0 * config.particle_radius).powi(3),
        };
        Ok(Self {
            kernel: DensityKernelFn::new(config.density_kernel, config.kernel_radius),
            spiky: SpikyGrad::new(config.kernel_radius),
            fluid_volume,
            unilateral: config.unilateral,
        })
    }

    /// The density kernel W.
    pub fn kernel(&self) -> DensityKernelFn {
        self.kernel
    }

    /// V_f, the fluid particle volume: the one that puts the rest lattice at rest density
    /// (poly6), or (2r)³ (cubic spline, whose rest-lattice sum is then 0.99997).
    pub fn fluid_volume(&self) -> f32 {
        self.fluid_volume
    }

    /// C_i from the density ratio ρ_i/ρ0: `max(d − 1, 0)` when unilateral.
    #[inline]
    pub fn violation(&self, ratio: f32) -> f32 {
        let c = ratio - 1.0;
        if self.unilateral {
            c.max(0.0)
        } else {
            c
        }
    }
}

/// Σ W_poly6 over the cubic lattice of spacing 2r around the origin (origin included), in f64.
pub fn rest_lattice_sum(particle_radius: f32, kernel_radius: f32) -> f64 {
    lattice_sum(particle_radius, kernel_radius, i64::MAX)
}

/// Σ W_poly6 over the lattice points with y index ≤ `max_j`.
fn lattice_sum(particle_radius: f32, kernel_radius: f32, max_j: i64) -> f64 {
    let s = 2.0 * particle_radius as f64;
    let h = kernel_radius as f64;
    let k = 315.0 / (64.0 * std::f64::consts::PI * h.powi(9));
    let m = (h / s).ceil() as i64;
    let mut sum = 0.0;
    for i in -m..=m {
        for j in -m..=m.min(max_j) {
            for l in -m..=m {
                let r2 = s * s * (i * i + j * j + l * l) as f64;
                if r2 < h * h {
                    sum += k * (h * h - r2).powi(3);
                }
            }
        }
    }
    sum
}

/// Akinci's boundary over-fills the density next to a wall: a single layer of boundary
/// particles adds ~0.28 ρ0 to a lattice particle 2r from a flat wall, where the missing
/// fluid (the lattice layer at distance 2r) is worth ~0.19 ρ0 (poly6, h = 4r), so fluid
/// resting 2r from a wall would read 9 % compressed and be pushed off it every step. As the
/// fluid's ρ0 is calibrated on the lattice, the boundary volumes are scaled by
/// s = (missing lattice density) / (median boundary density at the probes b + 2r·n_b of the
/// flat boundary particles: those whose neighbours within h share their normal to 0.99).
/// Without flat particles (small, curved obstacles only) s = 1.
fn rest_boundary_scale(
    config: &SolverConfig,
    positions: &[Vec3],
    normals: &[Vec3],
    volumes: &[f32],
    cells: &CellList,
) -> f32 {
    let (r, h) = (config.particle_radius, config.kernel_radius);
    let missing = lattice_sum(r, h, -1) / rest_lattice_sum(r, h);
    let w = Poly6::new(h);
    let mut probes: Vec<f64> = (0..positions.len())
        .into_par_iter()
        .filter_map(|b| {
            let mut near = Vec::new();
            cells.query(positions[b], h, &mut near);
            if near
                .iter()
                .any(|&k| normals[k as usize].dot(normals[b]) < 0.99)
            {
                return None;
            }
            let q = positions[b] + normals[b] * (2.0 * r);
            near.clear();
            cells.query(q, h, &mut near);
            Some(
                near.iter()
                    .map(|&k| {
                        let k = k as usize;
                        volumes[k] as f64 * w.w((q - positions[k]).length_squared()) as f64
                    })
                    .sum::<f64>(),
            )
        })
        .collect();
    if probes.is_empty() {
        return 1.0;
    }
    probes.sort_unstable_by(f64::total_cmp);
    let median = probes[probes.len() / 2];
    if median > 0.0 {
        (missing / median) as f32
    } else {
        1.0
    }
}

/// Neighbour lists at candidate positions, built with a skin and reused while valid.
///
/// The fluid lists hold while no particle has moved more than skin/2 since they were built
/// (a pair then moved together by at most the skin). The boundary is static, so a
/// particle's boundary list holds while that particle alone stays within the skin of where
/// the list was made: a refresh keeps the boundary lists and wall pairs of the particles
/// that moved at most skin/2 (they then hold for the next skin/2 as well) and queries the
/// others again, as Verlet lists against a static set are kept per particle.
#[derive(Clone, Debug)]
pub struct Neighborhood {
    /// Fluid neighbours of each fluid particle (self excluded): every pair closer than h
    /// while no particle is more than skin/2 from `built_at`.
    pub(crate) fluid: NeighborLists,
    /// Boundary neighbours of each fluid particle: every boundary particle closer than h
    /// while it is within skin/2 of its `boundary_at`.
    pub(crate) boundary: NeighborLists,
    /// The boundary particles of each fluid particle's non-penetration constraint.
    pub(crate) walls: NeighborLists,
    /// Where the fluid lists were made.
    built_at: Vec<Vec3>,
    /// Where each particle's boundary list and wall pairs were made.
    boundary_at: Vec<Vec3>,
    skin: f32,
}

/// Neighbour lists that an earlier stage already searched, for a solve to start from
/// instead of searching again: the network's, at the positions x* it convolved (DLF's
/// radius 4.5r = h + r/2 for the solve's h = 4r: as wide as the solve's own search with
/// a skin of r/2, wider with the default r/4).
///
/// Every fluid pair, and every fluid–boundary pair, strictly closer than `radius` at `at`
/// must be listed, the fluid lists without the particle itself (as
/// [`CellList::neighbors`] gives them); extra pairs are allowed. The solve uses them when
/// `radius` exceeds h by at least half the configured skin, with the smaller of the skin
/// and radius − h as its skin; else it searches as usual.
#[derive(Clone, Debug)]
pub struct SearchedLists {
    /// The fluid positions the lists were searched at.
    pub at: Vec<Vec3>,
    /// The search radius (m).
    pub radius: f32,
    /// Fluid neighbours of each fluid particle, indices into the fluid.
    pub fluid: NeighborLists,
    /// Boundary neighbours of each fluid particle, indices into the solver's boundary.
    pub boundary: NeighborLists,
}

impl SearchedLists {
    /// Refuses lists that do not match `n` fluid and `n_boundary` boundary particles, or
    /// are not well-formed CSR.
    pub(crate) fn check(&self, n: usize, n_boundary: usize) -> Result<(), EnergyError> {
        let per = "fluid particle";
        if self.at.len() != n {
            return Err(EnergyError::Length {
                what: "searched positions",
                got: self.at.len(),
                expected: n,
                per,
            });
        }
        check_finite("searched positions", &self.at)?;
        for (what, lists, targets) in [
            ("searched fluid lists", &self.fluid, n),
            ("searched boundary lists", &self.boundary, n_boundary),
        ] {
            let o = &lists.offsets;
            if o.len() != n + 1 {
                return Err(EnergyError::Length {
                    what,
                    got: o.len().saturating_sub(1),
                    expected: n,
                    per,
                });
            }
            let problem = if o[0] != 0 || o[n] as usize != lists.indices.len() {
                Some("offsets do not span the indices".to_string())
            } else if o.windows(2).any(|w| w[0] > w[1]) {
                Some("offsets decrease".to_string())
            } else {
                lists
                    .indices
                    .iter()
                    .find(|&&j| j as usize >= targets)
                    .map(|j| format!("index {j} out of range (0..{targets})"))
            };
            if let Some(problem) = problem {
                return Err(EnergyError::Lists { what, problem });
            }
        }
        Ok(())
    }
}

fn empty_lists(n: usize) -> NeighborLists {
    NeighborLists {
        offsets: vec![0; n + 1],
        indices: Vec::new(),
    }
}

/// One CSR list from per-particle lists, in particle order.
fn join_lists<'a>(n: usize, list: impl Fn(usize) -> &'a [u32]) -> NeighborLists {
    let mut offsets = Vec::with_capacity(n + 1);
    offsets.push(0u32);
    let mut indices = Vec::new();
    for i in 0..n {
        indices.extend_from_slice(list(i));
        offsets.push(indices.len() as u32);
    }
    NeighborLists { offsets, indices }
}

/// The fluid lists at `p` within `radius`, self excluded.
fn fluid_lists(p: &[Vec3], radius: f32) -> NeighborLists {
    if p.is_empty() {
        empty_lists(0)
    } else {
        CellList::new(p, radius).neighbors(p, radius, true)
    }
}

/// The wall pairs of a particle on its path from `x` to `p`: the boundary particles b
/// within `boundary_search` of the path whose tangent plane x is not more than d_min
/// behind. `candidates` are its boundary neighbours within `radius` of p.
///
/// Every such b lies within |p − x| + boundary_search of p, so for all but the fastest
/// particles the pairs are a filter of `candidates`; a longer path is covered by queries
/// along it.
fn wall_pairs(
    config: &SolverConfig,
    boundary: &BoundarySet,
    cells: &CellList,
    (x, p): (Vec3, Vec3),
    candidates: &[u32],
    radius: f32,
) -> Vec<u32> {
    let rs = config.boundary_search;
    let dmin = config.boundary_distance;
    let seg = p - x;
    let len = seg.length();
    let near_path = |b: &u32| {
        let q = boundary.positions[*b as usize];
        segment_distance_squared(x, seg, q) <= rs * rs
    };
    if len + rs <= radius {
        // One pass, the cheap test first: b is within rs of the path only if it is within
        // len + rs of p (most candidates are not; padded against rounding, the exact test
        // decides).
        let reach2 = (len + rs) * (len + rs) * (1.0 + 1e-4);
        let mut out: Vec<u32> = candidates
            .iter()
            .copied()
            .filter(|&b| {
                let k = b as usize;
                let q = boundary.positions[k];
                (q - p).length_squared() <= reach2
                    && segment_distance_squared(x, seg, q) <= rs * rs
                    && boundary.normals[k].dot(x - q) >= -dmin
            })
            .collect();
        out.sort_unstable();
        return out;
    }
    // Balls of radius q every 2·√(q² − rs²) along the path cover its rs-capsule
    // (q > rs: rs ≤ h < h + skin).
    let q = (1.25 * rs).min(radius);
    let spacing = 2.0 * (q * q - rs * rs).sqrt();
    let k = (len / spacing).ceil().max(1.0) as usize;
    let mut out = Vec::new();
    for s in 0..=k {
        let c = x + seg * (s as f32 / k as f32);
        cells.query(c, q, &mut out);
    }
    out.sort_unstable();
    out.dedup();
    out.retain(|&b| {
        let k = b as usize;
        near_path(&b) && boundary.normals[k].dot(x - boundary.positions[k]) >= -dmin
    });
    out
}

/// A particle's boundary list searched again at `p` within `radius`, with its wall pairs
/// on its path from `x`.
fn requery_boundary(
    config: &SolverConfig,
    boundary: &BoundarySet,
    cells: &CellList,
    (x, p): (Vec3, Vec3),
    radius: f32,
) -> (Vec<u32>, Vec<u32>) {
    let mut near = Vec::new();
    cells.query(p, radius, &mut near);
    let walls = wall_pairs(config, boundary, cells, (x, p), &near, radius);
    (near, walls)
}

impl Neighborhood {
    /// Lists for fluid starting at `x` with candidate positions `p`.
    ///
    /// The wall pairs of particle i are those of [`wall_pairs`] on its path from x_i to p_i
    /// (so a particle that would cross a wall in one step still sees it); boundary
    /// particles facing away (the far side of an obstacle or of a thin wall) belong to
    /// another side and are left out.
    pub(crate) fn build(
        config: &SolverConfig,
        boundary: &BoundarySet,
        x: &[Vec3],
        p: &[Vec3],
    ) -> Self {
        let n = p.len();
        let sk = skin(config);
        let radius = config.kernel_radius + sk;
        let fluid = fluid_lists(p, radius);
        let (bnd, walls) = match &boundary.cells {
            None => (empty_lists(n), empty_lists(n)),
            Some(cells) => {
                let bnd = cells.neighbors(p, radius, false);
                let per: Vec<Vec<u32>> = (0..n)
                    .into_par_iter()
                    .map(|i| wall_pairs(config, boundary, cells, (x[i], p[i]), bnd.of(i), radius))
                    .collect();
                let walls = join_lists(n, |i| &per[i]);
                (bnd, walls)
            }
        };
        Self {
            fluid,
            boundary: bnd,
            walls,
            built_at: p.to_vec(),
            boundary_at: p.to_vec(),
            skin: sk,
        }
    }

    /// Lists for fluid starting at `x` with candidate positions `p` that start from
    /// `searched` (see [`SearchedLists`]; checked, with `searched.radius` − h ≥ skin/2).
    ///
    /// The searched fluid lists are kept unless some particle moved more than skin/2 from
    /// where it was searched. A particle within skin/2 of that keeps its searched
    /// boundary list, and its wall pairs are chosen from it (it holds every boundary
    /// particle within radius − |p − at| of p); the others are queried again, as by
    /// [`Neighborhood::refresh`].
    pub(crate) fn from_searched(
        config: &SolverConfig,
        boundary: &BoundarySet,
        x: &[Vec3],
        p: &[Vec3],
        searched: SearchedLists,
    ) -> Self {
        let n = p.len();
        // The searched radius may fall short of h + skin by rounding (4.5r against
        // 4r + r/2 in f32): the skin is what the lists hold.
        let skin = skin(config).min(searched.radius - config.kernel_radius);
        let at = searched.at;
        let mut nb = Self {
            fluid: searched.fluid,
            boundary: empty_lists(n),
            walls: empty_lists(n),
            built_at: at.clone(),
            boundary_at: p.to_vec(),
            skin,
        };
        let radius = config.kernel_radius + skin;
        if nb.stale(p) {
            nb.fluid = fluid_lists(p, radius);
            nb.built_at = p.to_vec();
        }
        let Some(cells) = &boundary.cells else {
            return nb;
        };
        let lim = (0.5 * skin).powi(2);
        let per: Vec<(Option<Vec<u32>>, Vec<u32>)> = (0..n)
            .into_par_iter()
            .map(|i| {
                let d2 = (p[i] - at[i]).length_squared();
                if d2 <= lim {
                    let reach = searched.radius - d2.sqrt();
                    let near = searched.boundary.of(i);
                    let walls = wall_pairs(config, boundary, cells, (x[i], p[i]), near, reach);
                    (None, walls)
                } else {
                    let (near, walls) =
                        requery_boundary(config, boundary, cells, (x[i], p[i]), radius);
                    (Some(near), walls)
                }
            })
            .collect();
        nb.boundary = join_lists(n, |i| {
            per[i].0.as_deref().unwrap_or(searched.boundary.of(i))
        });
        nb.walls = join_lists(n, |i| &per[i].1);
        for (i, (fresh, _)) in per.iter().enumerate() {
            if fresh.is_none() {
                nb.boundary_at[i] = at[i];
            }
        }
        nb
    }

    /// Rebuilds the fluid lists at `p`, and the boundary lists and wall pairs of the
    /// particles that moved more than skin/2 from where theirs were made (see
    /// [`Neighborhood`]); the others keep theirs.
    ///
    /// (Remaking only the moved particles' fluid lists would be exact too, queried at
    /// h + 3·skin/2; but the others then keep older references and go stale one after
    /// another: measured on the held-out scenes, five times as many refreshes cost more
    /// than the full builds they replace.)
    pub(crate) fn refresh(
        &mut self,
        config: &SolverConfig,
        boundary: &BoundarySet,
        x: &[Vec3],
        p: &[Vec3],
    ) {
        let radius = config.kernel_radius + self.skin;
        self.fluid = fluid_lists(p, radius);
        self.built_at = p.to_vec();
        let Some(cells) = &boundary.cells else {
            return;
        };
        let lim = (0.5 * self.skin).powi(2);
        let fresh: Vec<Option<(Vec<u32>, Vec<u32>)>> = (0..p.len())
            .into_par_iter()
            .map(|i| {
                ((p[i] - self.boundary_at[i]).length_squared() > lim)
                    .then(|| requery_boundary(config, boundary, cells, (x[i], p[i]), radius))
            })
            .collect();
        if fresh.iter().all(Option::is_none) {
            return;
        }
        let (old_boundary, old_walls) = (&self.boundary, &self.walls);
        let boundary = join_lists(p.len(), |i| {
            fresh[i].as_ref().map_or(old_boundary.of(i), |f| &f.0)
        });
        let walls = join_lists(p.len(), |i| {
            fresh[i].as_ref().map_or(old_walls.of(i), |f| &f.1)
        });
        (self.boundary, self.walls) = (boundary, walls);
        for (i, f) in fresh.iter().enumerate() {
            if f.is_some() {
                self.boundary_at[i] = p[i];
            }
        }
    }

    /// Whether some particle has moved more than skin/2 since the fluid lists were made.
    pub(crate) fn stale(&self, p: &[Vec3]) -> bool {
        let lim = (0.5 * self.skin).powi(2);
        p.par_iter()
            .zip(&self.built_at)
            .any(|(a, b)| (*a - *b).length_squared() > lim)
    }
}

/// The constraint set of one solve: density and boundary, with their weights.
#[derive(Clone, Debug)]
pub(crate) struct Constraints<'a> {
    pub config: &'a SolverConfig,
    pub density: &'a DensityConstraint,
    pub boundary: &'a BoundarySet,
}

impl Constraints<'_> {
    /// ρ_i/ρ0 at positions p (eq. 6, normalised).
    pub fn density_ratios(&self, p: &[Vec3], nb: &Neighborhood) -> Vec<f32> {
        (0..p.len())
            .into_par_iter()
            .map(|i| self.density_ratio_of(i, p, nb))
            .collect()
    }

    /// Particle `i`'s density ratio at `p`: its own kernel value and its fluid and boundary
    /// neighbours'.
    ///
    /// The kernel is evaluated [`LANES`] pairs at a time ([`DensityKernelFn::w_lanes`]) and
    /// summed in list order, so the result has the bits of the pair-by-pair sum.
    fn density_ratio_of(&self, i: usize, p: &[Vec3], nb: &Neighborhood) -> f32 {
        let w = &self.density.kernel;
        let b = self.boundary;
        let pi = p[i];
        let (mut r2, mut wv) = ([0.0f32; LANES], [0.0f32; LANES]);
        let mut s = w.w(0.0);
        for chunk in nb.fluid.of(i).chunks(LANES) {
            for (r, &j) in r2.iter_mut().zip(chunk) {
                *r = (pi - p[j as usize]).length_squared();
            }
            w.w_lanes(&r2, &mut wv);
            for &v in &wv[..chunk.len()] {
                s += v;
            }
        }
        let mut sb = 0.0;
        for chunk in nb.boundary.of(i).chunks(LANES) {
            for (r, &k) in r2.iter_mut().zip(chunk) {
                *r = (pi - b.positions[k as usize]).length_squared();
            }
            w.w_lanes(&r2, &mut wv);
            for (&k, &v) in chunk.iter().zip(&wv) {
                sb += b.volumes[k as usize] * v;
            }
        }
        self.density.fluid_volume * s + sb
    }

    /// [`Self::density_ratios`] at `p` given the ratios `previous` at `p_previous` with the
    /// same neighbour lists: only particles that moved (any bit of their position changed)
    /// or have a fluid neighbour that moved are summed again, so the result has the bits of
    /// the full sum. A Jacobi iteration moves only the particles near violated
    /// constraints, so most of the fluid is skipped.
    pub fn density_ratios_update(
        &self,
        p: &[Vec3],
        p_previous: &[Vec3],
        previous: &[f32],
        nb: &Neighborhood,
    ) -> Vec<f32> {
        let moved: Vec<bool> = p.par_iter().zip(p_previous).map(|(a, b)| a != b).collect();
        if !moved.contains(&true) {
            return previous.to_vec();
        }
        (0..p.len())
            .into_par_iter()
            .map(|i| {
                if !moved[i] && !nb.fluid.of(i).iter().any(|&j| moved[j as usize]) {
                    return previous[i];
                }
                self.density_ratio_of(i, p, nb)
            })
            .collect()
    }

    pub fn violations(&self, ratios: &[f32]) -> Vec<f32> {
        ratios.iter().map(|&d| self.density.violation(d)).collect()
    }

    /// φ_ib = max(0, d_min − n_b·(p_i − b)) for each wall pair of particle i, with b.
    #[inline]
    fn wall_violations<'b>(
        &'b self,
        i: usize,
        pi: Vec3,
        nb: &'b Neighborhood,
    ) -> impl Iterator<Item = (f32, Vec3)> + 'b {
        let b = self.boundary;
        let dmin = self.config.boundary_distance;
        nb.walls.of(i).iter().map(move |&k| {
            let k = k as usize;
            let n = b.normals[k];
            ((dmin - n.dot(pi - b.positions[k])).max(0.0), n)
        })
    }

    /// w_ρ·Σ_i C_i², summed in index order in f64 (the same bits on any thread count).
    pub fn density_energy(&self, c: &[f32]) -> f64 {
        self.config.density_weight * c.iter().map(|&c| (c as f64) * (c as f64)).sum::<f64>()
    }

    /// w_b·Σ_(i,b) φ_ib², in index order in f64.
    pub fn boundary_energy(&self, p: &[Vec3], nb: &Neighborhood) -> f64 {
        if self.config.boundary_weight == 0.0 {
            return 0.0;
        }
        let per: Vec<f64> = (0..p.len())
            .into_par_iter()
            .map(|i| {
                self.wall_violations(i, p[i], nb)
                    .map(|(v, _)| (v as f64) * (v as f64))
                    .sum::<f64>()
            })
            .collect();
        self.config.boundary_weight * per.iter().sum::<f64>()
    }

    /// ∇_p of w_ρ·Σ_i C_i² with the exact kernel gradient:
    /// g_k = 2w_ρ·[V_f·Σ_j (C_k + C_j)·∇W(p_k − p_j) + C_k·Σ_b V_b·∇W(p_k − b)]
    /// (the self term of ∂C_k/∂p_k and the neighbour terms ∂C_j/∂p_k, with
    /// ∇W(p_j − p_k) = −∇W(p_k − p_j)).
    pub fn density_gradient(&self, p: &[Vec3], nb: &Neighborhood, c: &[f32]) -> Vec<Vec3> {
        let w = &self.density.kernel;
        let vf = self.density.fluid_volume;
        let b = self.boundary;
        let scale = (2.0 * self.config.density_weight) as f32;
        (0..p.len())
            .into_par_iter()
            .map(|k| {
                let pk = p[k];
                let ck = c[k];
                let mut g = Vec3::ZERO;
                for &j in nb.fluid.of(k) {
                    let j = j as usize;
                    let s = ck + c[j];
                    if s != 0.0 {
                        g += w.grad(pk - p[j]) * s;
                    }
                }
                let mut gb = Vec3::ZERO;
                if ck != 0.0 {
                    for &m in nb.boundary.of(k) {
                        let m = m as usize;
                        gb += w.grad(pk - b.positions[m]) * b.volumes[m];
                    }
                }
                (g * vf + gb * ck) * scale
            })
            .collect()
    }

    /// Adds ∇_p of w_b·Σ φ_ib² to `g`: −2w_b·Σ_b φ_ib·n_b.
    pub fn add_boundary_gradient(&self, p: &[Vec3], nb: &Neighborhood, g: &mut [Vec3]) {
        let s = (2.0 * self.config.boundary_weight) as f32;
        if s == 0.0 {
            return;
        }
        g.par_iter_mut().enumerate().for_each(|(i, gi)| {
            for (v, n) in self.wall_violations(i, p[i], nb) {
                *gi -= n * (s * v);
            }
        });
    }

    /// One PBD Jacobi step on the density constraints (eq. 7–9) with inverse masses `w`:
    /// λ_i = −C_i / (Σ_k w_k‖∇_k C_i‖² + ε), and
    /// Δp_k = w_k·[V_f·Σ_j (λ_k + λ_j)·∇W(p_k − p_j) + λ_k·Σ_b V_b·∇W(p_k − b)],
    /// where ∇W is the spiky gradient (Macklin & Müller 2013; not the exact gradient of the
    /// density) or the density kernel's exact one, by config. Corrections longer than
    /// `max_step` are shortened.
    pub fn jacobi_density(
        &self,
        p: &[Vec3],
        nb: &Neighborhood,
        c: &[f32],
        inv_mass: &[f32],
    ) -> Vec<Vec3> {
        let vf = self.density.fluid_volume;
        let b = self.boundary;
        let (kernel, spiky) = (self.density.kernel, self.density.spiky);
        // The gradients of up to LANES pairs at once, each with the bits of its own
        // evaluation.
        let grads = |pairs: &PairLanes, out: &mut [Vec3; LANES], n: usize| match self
            .config
            .jacobi_gradient
        {
            JacobiGradient::Spiky => spiky.grad_lanes(pairs, out),
            JacobiGradient::Exact => {
                for (o, x) in out.iter_mut().zip(&pairs.offsets).take(n) {
                    *o = kernel.grad(*x);
                }
            }
        };
        let eps = self.config.epsilon;
        // λ_i, and g_i = V_f·Σ_j ∇W(p_i − p_j) + Σ_b V_b·∇W(p_i − b), of each violated
        // constraint (zero elsewhere).
        let own: Vec<(f32, Vec3)> = (0..p.len())
            .into_par_iter()
            .map(|i| {
                if c[i] == 0.0 {
                    return (0.0, Vec3::ZERO);
                }
                let pi = p[i];
                let (mut pairs, mut g) = (PairLanes::default(), [Vec3::ZERO; LANES]);
                let mut gi = Vec3::ZERO;
                let mut others = 0.0f64;
                for chunk in nb.fluid.of(i).chunks(LANES) {
                    pairs.load(pi, chunk.iter().map(|&j| p[j as usize]));
                    grads(&pairs, &mut g, chunk.len());
                    for (&j, g) in chunk.iter().zip(&g) {
                        let g = *g * vf;
                        gi += g;
                        others += inv_mass[j as usize] as f64 * g.length_squared() as f64;
                    }
                }
                for chunk in nb.boundary.of(i).chunks(LANES) {
                    pairs.load(pi, chunk.iter().map(|&m| b.positions[m as usize]));
                    grads(&pairs, &mut g, chunk.len());
                    for (&m, g) in chunk.iter().zip(&g) {
                        gi += *g * b.volumes[m as usize];
                    }
                }
                let denom = inv_mass[i] as f64 * gi.length_squared() as f64 + others + eps;
                ((-(c[i] as f64) / denom) as f32, gi)
            })
            .collect();
        let max_step = self.config.max_step;
        // Δp_k regrouped as w_k·[λ_k·g_k + V_f·Σ_j λ_j·∇W(p_k − p_j)]: λ_k's part is g_k
        // from above, so only the pairs with a violated neighbour j are evaluated again,
        // LANES at a time.
        (0..p.len())
            .into_par_iter()
            .map(|k| {
                let pk = p[k];
                let (lk, gk) = own[k];
                let (mut pairs, mut g) = (PairLanes::default(), [Vec3::ZERO; LANES]);
                let mut sum = Vec3::ZERO;
                let mut add_lanes = |js: &[u32], sum: &mut Vec3| {
                    pairs.load(pk, js.iter().map(|&j| p[j as usize]));
                    grads(&pairs, &mut g, js.len());
                    for (&j, g) in js.iter().zip(&g) {
                        *sum += *g * own[j as usize].0;
                    }
                };
                let (mut violated, mut m) = ([0u32; LANES], 0);
                for &j in nb.fluid.of(k) {
                    if own[j as usize].0 != 0.0 {
                        violated[m] = j;
                        m += 1;
                        if m == LANES {
                            add_lanes(&violated, &mut sum);
                            m = 0;
                        }
                    }
                }
                if m > 0 {
                    add_lanes(&violated[..m], &mut sum);
                }
                clamp_length((gk * lk + sum * vf) * inv_mass[k], max_step)
            })
            .collect()
    }

    /// Projects each particle onto its most violated wall half-space, n_b·(p − b) ≥ d_min
    /// (the boundary is static, so the whole correction goes to the fluid particle).
    pub fn project_walls(&self, p: &mut [Vec3], nb: &Neighborhood) {
        p.par_iter_mut().enumerate().for_each(|(i, pi)| {
            let worst = self
                .wall_violations(i, *pi, nb)
                .fold((0.0f32, Vec3::ZERO), |a, b| if b.0 > a.0 { b } else { a });
            if worst.0 > 0.0 {
                *pi += worst.1 * worst.0;
            }
        });
    }
}

/// The squared distance from `q` to the segment from `a` to `a + seg`.
#[inline]
fn segment_distance_squared(a: Vec3, seg: Vec3, q: Vec3) -> f32 {
    let l2 = seg.length_squared();
    let t = if l2 > 0.0 {
        ((q - a).dot(seg) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (a + seg * t - q).length_squared()
}

#[inline]
pub(crate) fn clamp_length(v: Vec3, max: f32) -> Vec3 {
    let l2 = v.length_squared();
    if l2 > max * max {
        v * (max / l2.sqrt())
    } else {
        v
    }
}

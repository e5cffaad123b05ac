//! SolveDynamics (Algorithm 2) and UPDATE (eq. 10).

use glam::Vec3;
use rayon::prelude::*;
use serde::Serialize;

use crate::constraint::{check_finite, Constraints, Neighborhood, SearchedLists};
use crate::{BoundarySet, DensityConstraint, EnergyError, Method, SolverConfig};

/// The pieces of the energy at one state. c, the quantity Algorithm 2 drives below
/// c_threshold, is [`EnergyTerms::constraint`]; the learned metric is reported beside it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct EnergyTerms {
    /// w_ρ·Σ_i C_i² (eq. 5).
    pub density: f64,
    /// w_b·Σ_(i,b) φ_ib².
    pub boundary: f64,
    /// Σ_i a_i‖Y_i − Ŷ_i‖², the learned term.
    pub metric: f64,
}

impl EnergyTerms {
    /// The constraint energy c = density + boundary.
    pub fn constraint(&self) -> f64 {
        self.density + self.boundary
    }

    /// Everything, c + metric.
    pub fn total(&self) -> f64 {
        self.density + self.boundary + self.metric
    }
}

/// ∇_Y of each energy term, one vector per particle.
#[derive(Clone, Debug, Default)]
pub struct EnergyGradients {
    pub density: Vec<Vec3>,
    pub boundary: Vec<Vec3>,
    pub metric: Vec<Vec3>,
}

/// What [`Solver::solve_dynamics`] returns.
#[derive(Clone, Debug)]
pub struct Solution {
    /// The optimised update Ŷ* (the best iterate when not converged).
    pub y: Vec<Vec3>,
    /// Steps taken.
    pub iterations: u32,
    /// The energy terms at `y`; `terms.constraint()` is the final c.
    pub terms: EnergyTerms,
    /// Whether c fell below c_threshold.
    pub converged: bool,
    /// How many times the neighbour lists were rebuilt (see [`SolverConfig::skin`]).
    pub rebuilds: u32,
    /// c of every iterate, the initial guess first (for convergence plots and tests).
    pub history: Vec<f64>,
}

/// The energy-based constrained solver for one scene: its config, the density constraint
/// and the static boundary.
#[derive(Clone, Debug)]
pub struct Solver {
    config: SolverConfig,
    density: DensityConstraint,
    boundary: BoundarySet,
}

/// One fluid state and its learned prediction, checked.
pub(crate) struct Input<'a> {
    y_hat: &'a [Vec3],
    /// Inverse masses w_i = 1/a_i (1 without confidences).
    inv_mass: Vec<f32>,
    confidence: Option<&'a [f32]>,
}

impl Solver {
    /// A solver for the boundary particles `boundary` with inward unit `normals`.
    pub fn new(
        config: SolverConfig,
        boundary: &[Vec3],
        normals: &[Vec3],
    ) -> Result<Self, EnergyError> {
        let boundary = BoundarySet::new(boundary, normals, &config)?;
        Ok(Self {
            density: DensityConstraint::new(&config)?,
            config,
            boundary,
        })
    }

    pub fn config(&self) -> &SolverConfig {
        &self.config
    }

    pub fn density_constraint(&self) -> &DensityConstraint {
        &self.density
    }

    pub fn boundary(&self) -> &BoundarySet {
        &self.boundary
    }

    pub(crate) fn constraints(&self) -> Constraints<'_> {
        Constraints {
            config: &self.config,
            density: &self.density,
            boundary: &self.boundary,
        }
    }

    pub(crate) fn input<'a>(
        &self,
        x: &'a [Vec3],
        y: &[Vec3],
        y_hat: &'a [Vec3],
        confidence: Option<&'a [f32]>,
    ) -> Result<Input<'a>, EnergyError> {
        let n = x.len();
        for (what, len) in [("Y", y.len()), ("Ŷ", y_hat.len())] {
            if len != n {
                return Err(EnergyError::Length {
                    what,
                    got: len,
                    expected: n,
                    per: "fluid particle",
                });
            }
        }
        check_finite("positions", x)?;
        check_finite("Y", y)?;
        check_finite("Ŷ", y_hat)?;
        let inv_mass = match confidence {
            None => vec![1.0; n],
            Some(a) => {
                if a.len() != n {
                    return Err(EnergyError::Length {
                        what: "confidences",
                        got: a.len(),
                        expected: n,
                        per: "fluid particle",
                    });
                }
                if let Some(index) = a.iter().position(|v| !v.is_finite()) {
                    return Err(EnergyError::NonFinite {
                        what: "confidences",
                        index,
                        value: a[index].to_string(),
                    });
                }
                if let Some(index) = a.iter().position(|&v| v < 0.0) {
                    return Err(EnergyError::NegativeConfidence {
                        index,
                        value: a[index],
                    });
                }
                a.iter()
                    .map(|&a| 1.0 / a.max(self.config.min_confidence))
                    .collect()
            }
        };
        Ok(Input {
            y_hat,
            inv_mass,
            confidence,
        })
    }

    pub(crate) fn neighborhood(&self, x: &[Vec3], p: &[Vec3]) -> Neighborhood {
        Neighborhood::build(&self.config, &self.boundary, x, p)
    }

    /// ρ_i/ρ0 at the candidate positions x + Y (eq. 6 normalised by the rest lattice).
    pub fn density_ratios(&self, x: &[Vec3], y: &[Vec3]) -> Result<Vec<f32>, EnergyError> {
        self.input(x, y, y, None)?;
        let p = add(x, y);
        Ok(self
            .constraints()
            .density_ratios(&p, &self.neighborhood(x, &p)))
    }

    /// The energy terms at Y for fluid at `x`, with the learned prediction Ŷ and
    /// confidences a (all 1 when `None`).
    pub fn energy(
        &self,
        x: &[Vec3],
        y: &[Vec3],
        y_hat: &[Vec3],
        confidence: Option<&[f32]>,
    ) -> Result<EnergyTerms, EnergyError> {
        let input = self.input(x, y, y_hat, confidence)?;
        let p = add(x, y);
        let nb = self.neighborhood(x, &p);
        Ok(self.terms(&input, y, &p, &nb))
    }

    /// The energy terms and their exact gradients ∇_Y at Y (see [`Solver::energy`]).
    pub fn gradient(
        &self,
        x: &[Vec3],
        y: &[Vec3],
        y_hat: &[Vec3],
        confidence: Option<&[f32]>,
    ) -> Result<(EnergyTerms, EnergyGradients), EnergyError> {
        let input = self.input(x, y, y_hat, confidence)?;
        let p = add(x, y);
        let nb = self.neighborhood(x, &p);
        Ok(self.terms_and_gradients(&input, y, &p, &nb))
    }

    pub(crate) fn terms_and_gradients(
        &self,
        input: &Input,
        y: &[Vec3],
        p: &[Vec3],
        nb: &Neighborhood,
    ) -> (EnergyTerms, EnergyGradients) {
        let k = self.constraints();
        let c = k.violations(&k.density_ratios(p, nb));
        let density = k.density_gradient(p, nb, &c);
        let mut boundary = vec![Vec3::ZERO; p.len()];
        k.add_boundary_gradient(p, nb, &mut boundary);
        let metric = (0..y.len())
            .map(|i| (y[i] - input.y_hat[i]) * (2.0 * confidence(input.confidence, i)))
            .collect();
        (
            self.terms(input, y, p, nb),
            EnergyGradients {
                density,
                boundary,
                metric,
            },
        )
    }

    fn terms(&self, input: &Input, y: &[Vec3], p: &[Vec3], nb: &Neighborhood) -> EnergyTerms {
        let k = self.constraints();
        let c = k.violations(&k.density_ratios(p, nb));
        EnergyTerms {
            density: k.density_energy(&c),
            boundary: k.boundary_energy(p, nb),
            metric: metric_energy(input, y),
        }
    }

    /// SolveDynamics (Algorithm 2) from the initial update `y0` (the velocity-based guess
    /// plus the predictor's output, which is also the learned prediction Ŷ of the metric)
    /// for fluid at `x`. With confidences a_i the steps are weighted by the inverse masses
    /// w_i = 1/a_i: the constraints are projected in the metric Σ a_i‖Y_i − Ŷ_i‖², so
    /// confident particles move less (mass-weighted PBD started from Ŷ).
    ///
    /// Iterates c = f_c(Y) and stops when c < c_threshold (or, with
    /// `c_threshold_per_particle` = τ, when c < n·τ with its boundary part below
    /// c_threshold) or after N_max steps. Returns the last iterate when converged, else the
    /// one with the lowest c.
    pub fn solve_dynamics(
        &self,
        x: &[Vec3],
        y0: &[Vec3],
        confidence: Option<&[f32]>,
    ) -> Result<Solution, EnergyError> {
        self.solve_dynamics_from(x, y0, confidence, None)
    }

    /// [`Solver::solve_dynamics`] starting from neighbour lists an earlier stage searched
    /// (the network's at x*; see [`SearchedLists`]) instead of searching at x + Y0. The
    /// lists are checked; ones searched at too small a radius are not used. The result
    /// differs from a fresh search only by the order of the sums (rounding).
    pub fn solve_dynamics_from(
        &self,
        x: &[Vec3],
        y0: &[Vec3],
        confidence: Option<&[f32]>,
        searched: Option<SearchedLists>,
    ) -> Result<Solution, EnergyError> {
        let input = self.input(x, y0, y0, confidence)?;
        let k = self.constraints();
        let cfg = &self.config;
        let mut y = y0.to_vec();
        let p0 = add(x, &y);
        let mut nb = match searched {
            Some(s) => {
                s.check(x.len(), self.boundary.len())?;
                if s.radius - cfg.kernel_radius >= 0.5 * cfg.skin {
                    Neighborhood::from_searched(cfg, &self.boundary, x, &p0, s)
                } else {
                    self.neighborhood(x, &p0)
                }
            }
            None => self.neighborhood(x, &p0),
        };
        // c, the density ratios and violations at Y, refreshing the neighbour lists when
        // stale. `previous` (positions and ratios with the current lists) lets the density
        // be summed again only around the particles that moved.
        let rebuilds = std::cell::Cell::new(0u32);
        let eval = |y: &[Vec3],
                    nb: &mut Neighborhood,
                    previous: Option<(&[Vec3], &[f32])>|
         -> Result<_, EnergyError> {
            let p = add(x, y);
            let ratios = if nb.stale(&p) {
                nb.refresh(&self.config, &self.boundary, x, &p);
                rebuilds.set(rebuilds.get() + 1);
                k.density_ratios(&p, nb)
            } else {
                match previous {
                    Some((pp, rp)) => k.density_ratios_update(&p, pp, rp, nb),
                    None => k.density_ratios(&p, nb),
                }
            };
            let cv = k.violations(&ratios);
            let parts = (k.density_energy(&cv), k.boundary_energy(&p, nb));
            if !(parts.0 + parts.1).is_finite() {
                return Err(EnergyError::Overflow("energy"));
            }
            Ok((parts, cv, p, ratios))
        };
        let (mut parts, mut cv, mut p, mut ratios) = eval(&y, &mut nb, None)?;
        let per_particle_bound = cfg.c_threshold_per_particle * x.len() as f64;
        let met = |(density, boundary): (f64, f64)| {
            let c = density + boundary;
            c < cfg.c_threshold || (boundary < cfg.c_threshold && c < per_particle_bound)
        };
        // (c, its parts, Y) of the lowest c so far, for a solve that does not converge.
        let mut best: Option<(f64, (f64, f64), Vec<Vec3>)> = None;
        let mut history = Vec::new();
        let mut iterations = 0u32;
        let mut converged = false;
        loop {
            let c = parts.0 + parts.1;
            history.push(c);
            // A converged solve returns this iterate, even where an earlier one had a lower
            // c with a wall violated beyond c_threshold.
            if met(parts) {
                converged = true;
                break;
            }
            if best.as_ref().is_none_or(|b| c < b.0) {
                best = Some((c, parts, y.clone()));
            }
            if iterations >= cfg.max_iterations {
                break;
            }
            let mut step: Vec<Vec3> = match cfg.method {
                Method::Global => {
                    let mut g = k.density_gradient(&p, &nb, &cv);
                    k.add_boundary_gradient(&p, &nb, &mut g);
                    let gg: f64 = g
                        .iter()
                        .zip(&input.inv_mass)
                        .map(|(g, &w)| w as f64 * g.length_squared() as f64)
                        .sum();
                    // Algorithm 2 line 7: λ = −c / (Σ‖∇f_c‖² + ε) (here in the metric w).
                    let lambda = -c / (gg + cfg.epsilon);
                    // Line 8 prints ΔY = −λ∇f_c, which with λ < 0 climbs the energy; the
                    // PBD step of eq. 7 is ΔY = +λ∇f_c.
                    let mut step: Vec<Vec3> = g
                        .iter()
                        .zip(&input.inv_mass)
                        .map(|(g, &w)| *g * (lambda as f32 * w))
                        .collect();
                    // Shorten the whole step (keeping its direction) if any particle would
                    // move more than max_step: near a vanishing gradient c/ε is huge.
                    let longest = step
                        .iter()
                        .map(|s| s.length_squared())
                        .fold(0.0f32, f32::max)
                        .sqrt();
                    if longest > cfg.max_step {
                        let s = cfg.max_step / longest;
                        step.iter_mut().for_each(|d| *d *= s);
                    }
                    step
                }
                Method::Jacobi => {
                    let d = k.jacobi_density(&p, &nb, &cv, &input.inv_mass);
                    let mut moved: Vec<Vec3> = p.iter().zip(&d).map(|(p, d)| *p + *d).collect();
                    k.project_walls(&mut moved, &nb);
                    moved.iter().zip(&p).map(|(a, b)| *a - *b).collect()
                }
            };
            // Backtracking: halve a step that does not lower c (the λ step overshoots
            // where the constraints are ill-conditioned, e.g. a block pressed on a floor).
            let mut halvings = 0;
            let (parts1, cv1, p1, ratios1, y1) = loop {
                let y1: Vec<Vec3> = y.iter().zip(&step).map(|(y, d)| *y + *d).collect();
                // The lists may have been rebuilt by an earlier halving: `ratios` and `p`
                // then belong to other lists, and the sum starts over.
                let lists = rebuilds.get();
                let (parts1, cv1, p1, ratios1) = eval(&y1, &mut nb, Some((&p, &ratios)))?;
                if parts1.0 + parts1.1 < c || halvings >= cfg.backtracking {
                    break (parts1, cv1, p1, ratios1, y1);
                }
                if rebuilds.get() != lists {
                    ratios = k.density_ratios(&p, &nb);
                }
                step.iter_mut().for_each(|d| *d *= 0.5);
                halvings += 1;
            };
            (parts, cv, p, ratios, y) = (parts1, cv1, p1, ratios1, y1);
            iterations += 1;
        }
        let ((density, boundary), y) = if converged {
            (parts, y)
        } else {
            let (_, parts, y) = best.expect("recorded before N_max ends the loop");
            (parts, y)
        };
        check_finite("Y", &y).map_err(|_| EnergyError::Overflow("update"))?;
        // The terms with the wall pairs the solve used (a particle's are chosen when its
        // boundary list is made, from its path x → x + Y at that time), so they match
        // `history`.
        let terms = EnergyTerms {
            density,
            boundary,
            metric: metric_energy(&input, &y),
        };
        Ok(Solution {
            y,
            iterations,
            terms,
            converged,
            rebuilds: rebuilds.get(),
            history,
        })
    }
}

fn confidence(a: Option<&[f32]>, i: usize) -> f32 {
    a.map_or(1.0, |a| a[i])
}

fn metric_energy(input: &Input, y: &[Vec3]) -> f64 {
    y.iter()
        .zip(input.y_hat)
        .enumerate()
        .map(|(i, (y, yh))| {
            confidence(input.confidence, i) as f64 * (*y - *yh).length_squared() as f64
        })
        .sum()
}

fn add(x: &[Vec3], y: &[Vec3]) -> Vec<Vec3> {
    x.par_iter().zip(y).map(|(a, b)| *a + *b).collect()
}

/// UPDATE (eq. 10): x' = x + Y, v' = Y/dt.
pub fn update(x: &[Vec3], y: &[Vec3], dt: f32) -> Result<(Vec<Vec3>, Vec<Vec3>), EnergyError> {
    if !(dt.is_finite() && dt > 0.0) {
        return Err(EnergyError::TimeStep(dt));
    }
    if y.len() != x.len() {
        return Err(EnergyError::Length {
            what: "Y",
            got: y.len(),
            expected: x.len(),
            per: "fluid particle",
        });
    }
    check_finite("positions", x)?;
    check_finite("Y", y)?;
    let xn = add(x, y);
    let v: Vec<Vec3> = y.iter().map(|y| *y / dt).collect();
    check_finite("velocity", &v).map_err(|_| EnergyError::Overflow("velocity"))?;
    Ok((xn, v))
}

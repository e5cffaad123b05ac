//! The CConv fluid network of DeepLagrangianFluids (`models/default_torch.py`): one step maps particle positions and velocities to the next ones.
//!
//! ```text
//! v* = v + dt·g,  x* = x + dt·(v + v*)/2                       (integration)
//! h0 = [conv(boundary normals → fluid), conv([1, v*, ν] fluid → fluid), dense([1, v*, ν])]
//! h1 = conv(relu h0) + dense(relu h0)                            96 → 64
//! h2 = conv(relu h1) + dense(relu h1) + h1                       64 → 64, residual
//! h3 = conv(relu h2) + dense(relu h2)                            64 → 3
//! x' = x* + h3/128,  v' = (x' − x)/dt
//! ```
//!
//! Fluid–fluid convolutions exclude the point itself. The optional viscosity channel (the
//! paper lists viscosity as an input; the released code has none) feeds ν·100 so that the
//! dataset's range 0.002–0.05 m²/s becomes O(1).

use glam::Vec3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rivulet_neighbors::{CellList, NeighborLists};
use serde::{Deserialize, Serialize};

use crate::conv::{ContinuousConv, ConvPairs, Dense, MatmulPrecision};

/// Why an architecture was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum NetworkError {
    #[error("`{field}` must be positive, got {value}")]
    NotPositive { field: &'static str, value: f32 },
    #[error("the last width must be 3 (the position correction), got {0}")]
    LastWidth(usize),
    #[error("layer widths must be positive")]
    ZeroWidth,
}

/// Scale of the viscosity input channel.
pub const VISCOSITY_FEATURE_SCALE: f32 = 100.0;

/// The architecture's settings (stored in every model file; every key but
/// `confidence_output` is required, so that a truncated file is refused).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Architecture {
    /// Particle radius r the model was trained for (spacing 2r).
    pub particle_radius: f32,
    /// Convolution radius R (DLF: 4.5 r, filter extent 2R).
    pub conv_radius: f32,
    /// Frame step in seconds (DLF: 1/50).
    pub dt: f32,
    pub gravity: [f32; 3],
    /// Feed per-particle viscosity as a fifth fluid input channel.
    pub viscosity_input: bool,
    /// Widths of the layer-0 branches and of layers 1–3.
    pub layer0_width: usize,
    pub widths: [usize; 3],
    /// Δx = out · output_scale (DLF: 1/128).
    pub output_scale: f32,
    /// A fourth output channel s_i: the confidence a_i = exp(s_i) of the particle's
    /// correction, the metric Σ_i a_i‖Y_i − Ŷ_i‖² of the energy solver's projection (the
    /// paper's learned energy term; DLF has none). Off: the reference's three outputs.
    #[serde(default, skip_serializing_if = "is_false")]
    pub confidence_output: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// |s_i| is clamped here before a_i = exp(s_i): confidences stay within e^±8 (a ratio of
/// 9·10⁶ between the stiffest and the softest particle), so the projection's inverse
/// masses stay finite.
pub const LOG_CONFIDENCE_LIMIT: f32 = 8.0;

impl Default for Architecture {
    fn default() -> Self {
        Architecture {
            particle_radius: 0.025,
            conv_radius: 4.5 * 0.025,
            dt: 1.0 / 50.0,
            gravity: [0.0, -9.81, 0.0],
            viscosity_input: true,
            layer0_width: 32,
            widths: [64, 64, 3],
            output_scale: 1.0 / 128.0,
            confidence_output: false,
        }
    }
}

impl Architecture {
    /// The reference's exact architecture (no viscosity channel, 692,902 parameters).
    pub fn reference() -> Self {
        Architecture {
            viscosity_input: false,
            ..Default::default()
        }
    }

    /// v* = v + dt·g, x* = x + dt·(v + v*)/2: the integration before the correction.
    pub fn integrate(&self, x: &[[f32; 3]], v: &[[f32; 3]]) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let (dt, g) = (self.dt, self.gravity);
        x.iter()
            .zip(v)
            .map(|(p, u)| {
                let w = [u[0] + dt * g[0], u[1] + dt * g[1], u[2] + dt * g[2]];
                let xs = [
                    p[0] + dt * 0.5 * (u[0] + w[0]),
                    p[1] + dt * 0.5 * (u[1] + w[1]),
                    p[2] + dt * 0.5 * (u[2] + w[2]),
                ];
                (xs, w)
            })
            .unzip()
    }

    /// The channels of the last layer: the position correction, plus the log-confidence.
    pub fn output_channels(&self) -> usize {
        3 + usize::from(self.confidence_output)
    }

    fn fluid_channels(&self) -> usize {
        if self.viscosity_input {
            5
        } else {
            4
        }
    }

    pub fn validate(&self) -> Result<(), NetworkError> {
        let positive = [
            ("particle_radius", self.particle_radius),
            ("conv_radius", self.conv_radius),
            ("dt", self.dt),
            ("output_scale", self.output_scale),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(NetworkError::NotPositive {
                    field: name,
                    value: v,
                });
            }
        }
        if self.widths[2] != 3 {
            return Err(NetworkError::LastWidth(self.widths[2]));
        }
        if self.layer0_width == 0 || self.widths.contains(&0) {
            return Err(NetworkError::ZeroWidth);
        }
        Ok(())
    }
}

/// One named parameter tensor, a range of the flat parameter vector.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
    pub len: usize,
}

#[derive(Clone, Copy, Debug)]
struct ConvSlot {
    op: ContinuousConv,
    filter: usize,
    bias: usize,
}

#[derive(Clone, Copy, Debug)]
struct DenseSlot {
    op: Dense,
    weight: usize,
    bias: usize,
}

/// The CConv network: its architecture and its parameters as one flat vector.
#[derive(Clone, Debug)]
pub struct CConvNet {
    pub architecture: Architecture,
    pub tensors: Vec<TensorSpec>,
    pub params: Vec<f32>,
    conv0_obstacle: ConvSlot,
    conv0_fluid: ConvSlot,
    dense0: DenseSlot,
    convs: [ConvSlot; 3],
    denses: [DenseSlot; 3],
}

/// The static boundary of a scene: particles with normals into the fluid, indexed once.
pub struct BoundaryParticles {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    index: Option<CellList>,
}

impl BoundaryParticles {
    pub fn new(positions: Vec<[f32; 3]>, normals: Vec<[f32; 3]>, radius: f32) -> Self {
        let index = (!positions.is_empty()).then(|| {
            let pts: Vec<Vec3> = positions.iter().map(|p| Vec3::from(*p)).collect();
            CellList::new(&pts, radius)
        });
        BoundaryParticles {
            positions,
            normals,
            index,
        }
    }

    /// Pushes every particle that came closer than `min_distance` to the boundary surface,
    /// or crossed it, back out along the normal of its nearest boundary particle (up to
    /// three times, for corners). Not part of DLF's method: an opt-in safeguard for
    /// predictions. Particles with no boundary particle within the conv radius are left
    /// alone. Returns how many particles moved.
    pub fn project_out(&self, x: &mut [[f32; 3]], min_distance: f32) -> usize {
        let Some(list) = &self.index else { return 0 };
        let radius = list.radius();
        let moved: Vec<bool> = x
            .par_iter_mut()
            .map_init(Vec::new, |near, p| {
                let mut any = false;
                for _ in 0..3 {
                    near.clear();
                    let q = Vec3::from(*p);
                    list.query(q, radius, near);
                    let Some(&b) = near.iter().min_by(|&&a, &&b| {
                        let da = q.distance_squared(Vec3::from(self.positions[a as usize]));
                        let db = q.distance_squared(Vec3::from(self.positions[b as usize]));
                        da.total_cmp(&db).then(a.cmp(&b))
                    }) else {
                        break;
                    };
                    let n = Vec3::from(self.normals[b as usize]);
                    let d = (q - Vec3::from(self.positions[b as usize])).dot(n);
                    if d >= min_distance {
                        break;
                    }
                    *p = (q + (min_distance - d) * n).into();
                    any = true;
                }
                any
            })
            .collect();
        moved.iter().filter(|&&m| m).count()
    }

    fn pairs(&self, fluid: &[[f32; 3]], radius: f32) -> ConvPairs {
        match &self.index {
            Some(list) => {
                let q: Vec<Vec3> = fluid.iter().map(|p| Vec3::from(*p)).collect();
                let lists = list.neighbors(&q, radius, false);
                ConvPairs::from_lists(fluid, &self.positions, &lists, radius)
            }
            None => ConvPairs::search(fluid, &[], radius, false),
        }
    }
}

/// Everything a backward pass of one step needs.
pub struct StepTape {
    pub fluid_pairs: ConvPairs,
    boundary_pairs: ConvPairs,
    features0: Vec<f32>,
    /// relu(h0), relu(h1), relu(h2).
    activations: [Vec<f32>; 3],
    /// a_i = exp(s_i) and whether s_i was inside ±[`LOG_CONFIDENCE_LIMIT`] (else its
    /// gradient is 0), with a confidence output.
    confidence: Option<Vec<(f32, bool)>>,
}

impl StepTape {
    /// The fluid neighbour count of each particle (the loss's N_i).
    pub fn neighbor_counts(&self) -> Vec<usize> {
        (0..self.fluid_pairs.n_out)
            .map(|i| self.fluid_pairs.count(i))
            .collect()
    }
}

/// The result of one step.
pub struct StepOutput {
    pub positions: Vec<[f32; 3]>,
    pub velocities: Vec<[f32; 3]>,
    /// x*, the positions the network saw.
    pub integrated: Vec<[f32; 3]>,
    /// The confidences a_i > 0 of the correction (see [`Architecture::confidence_output`]).
    pub confidence: Option<Vec<f32>>,
    /// The neighbour lists the step searched at x*, for a constraint solve after it; none
    /// when a tape is kept (training: the tape holds the pairs).
    pub lists: Option<StepLists>,
    pub tape: Option<StepTape>,
}

/// The pairs a step convolved: every pair strictly closer than `radius` (the conv radius)
/// at x*, fluid–fluid without self, and fluid–boundary.
#[derive(Clone, Debug, Default)]
pub struct StepLists {
    pub radius: f32,
    pub fluid: NeighborLists,
    pub boundary: NeighborLists,
}

/// Gradients of a step's inputs.
pub struct StepInputGradients {
    /// ∂L/∂v*.
    pub velocities: Vec<[f32; 3]>,
    /// ∂L/∂x* through the convolutions' geometry (only when asked for).
    pub positions: Option<Vec<[f32; 3]>>,
}

fn relu(x: &[f32]) -> Vec<f32> {
    x.iter().map(|v| v.max(0.0)).collect()
}

/// Xavier-uniform values (as torch's `xavier_uniform_`, with torch's fan rule for a
/// tensor whose first two dimensions are output and input).
fn xavier(rng: &mut ChaCha8Rng, out: &mut [f32], fan_in: usize, fan_out: usize) {
    let bound = (6.0 / (fan_in + fan_out) as f64).sqrt() as f32;
    for v in out {
        *v = rng.random_range(-bound..bound);
    }
}

impl CConvNet {
    /// A randomly initialised network (as the reference: Xavier-uniform weights, zero
    /// biases).
    pub fn new(architecture: Architecture, seed: u64) -> Result<Self, NetworkError> {
        architecture.validate()?;
        let mut net = Self::zeros(architecture);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for spec in net.tensors.clone() {
            let data = &mut net.params[spec.offset..spec.offset + spec.len];
            if spec.name.ends_with(".kernel") {
                // torch reads a [4, 4, 4, cin, cout] kernel's fans as 4·(4·cin·cout) each.
                let receptive: usize = spec.shape[2..].iter().product();
                xavier(
                    &mut rng,
                    data,
                    spec.shape[1] * receptive,
                    spec.shape[0] * receptive,
                );
            } else if spec.name.ends_with(".weight") {
                xavier(&mut rng, data, spec.shape[0], spec.shape[1]);
            }
        }
        Ok(net)
    }

    /// A network with every parameter zero (the layout only).
    pub fn zeros(architecture: Architecture) -> Self {
        let mut tensors = Vec::new();
        let mut offset = 0;
        let mut add = |name: String, shape: Vec<usize>| -> usize {
            let len = shape.iter().product();
            let at = offset;
            tensors.push(TensorSpec {
                name,
                shape,
                offset,
                len,
            });
            offset += len;
            at
        };
        let conv = |name: &str,
                    cin: usize,
                    cout: usize,
                    add: &mut dyn FnMut(String, Vec<usize>) -> usize| {
            let filter = add(format!("{name}.kernel"), vec![4, 4, 4, cin, cout]);
            let bias = add(format!("{name}.bias"), vec![cout]);
            ConvSlot {
                op: ContinuousConv::new(cin, cout),
                filter,
                bias,
            }
        };
        let dense = |name: &str,
                     cin: usize,
                     cout: usize,
                     add: &mut dyn FnMut(String, Vec<usize>) -> usize| {
            let weight = add(format!("{name}.weight"), vec![cin, cout]);
            let bias = add(format!("{name}.bias"), vec![cout]);
            DenseSlot {
                op: Dense::new(cin, cout),
                weight,
                bias,
            }
        };
        let a = &architecture;
        let cf = a.fluid_channels();
        let w0 = a.layer0_width;
        let conv0_fluid = conv("conv0_fluid", cf, w0, &mut add);
        let conv0_obstacle = conv("conv0_obstacle", 3, w0, &mut add);
        let dense0 = dense("dense0_fluid", cf, w0, &mut add);
        let mut cin = 3 * w0;
        let mut convs = Vec::new();
        let mut denses = Vec::new();
        for (k, &w) in a.widths.iter().enumerate() {
            let w = if k == 2 { a.output_channels() } else { w };
            convs.push(conv(&format!("conv{}", k + 1), cin, w, &mut add));
            denses.push(dense(&format!("dense{}", k + 1), cin, w, &mut add));
            cin = w;
        }
        let total = offset;
        CConvNet {
            architecture,
            tensors,
            params: vec![0.0; total],
            conv0_obstacle,
            conv0_fluid,
            dense0,
            convs: [convs[0], convs[1], convs[2]],
            denses: [denses[0], denses[1], denses[2]],
        }
    }

    /// A copy whose two hidden convolutions (conv1 and conv2, 64·96×64 and 64·64×64
    /// filters: nearly all of a step's flops) multiply at `precision`. The first layer,
    /// which sees the raw velocities, viscosity and normals, the output layer and the
    /// dense layers stay f32, as mixed-precision training keeps its first and last layers.
    pub fn with_matmul_precision(&self, precision: MatmulPrecision) -> CConvNet {
        let mut net = self.clone();
        for slot in &mut net.convs[..2] {
            slot.op = slot.op.with_precision(precision);
        }
        net
    }

    /// This network with a confidence output added (see
    /// [`Architecture::confidence_output`]): every trained weight kept, the new channel's
    /// weights and bias zero, so every a_i = 1 and the positions are unchanged. A network
    /// that already has one is returned as it is.
    pub fn with_confidence_output(&self) -> CConvNet {
        if self.architecture.confidence_output {
            return self.clone();
        }
        let mut wide = CConvNet::zeros(Architecture {
            confidence_output: true,
            ..self.architecture.clone()
        });
        for (old, new) in self.tensors.iter().zip(&wide.tensors) {
            debug_assert_eq!(old.name, new.name);
            let (cold, cnew) = (
                old.shape[old.shape.len() - 1],
                new.shape[new.shape.len() - 1],
            );
            // Row-major with the output channel last: copy each row into the wider one.
            let src = &self.params[old.offset..old.offset + old.len];
            let dst = &mut wide.params[new.offset..new.offset + new.len];
            for (s, d) in src.chunks(cold).zip(dst.chunks_mut(cnew)) {
                d[..cold].copy_from_slice(s);
            }
        }
        wide
    }

    pub fn parameter_count(&self) -> usize {
        self.params.len()
    }

    fn conv_params(&self, s: &ConvSlot) -> (&[f32], &[f32]) {
        (
            &self.params[s.filter..s.filter + s.op.filter_len()],
            &self.params[s.bias..s.bias + s.op.cout],
        )
    }

    fn dense_params(&self, s: &DenseSlot) -> (&[f32], &[f32]) {
        (
            &self.params[s.weight..s.weight + s.op.cin * s.op.cout],
            &self.params[s.bias..s.bias + s.op.cout],
        )
    }

    /// x*, v*: the integration before the correction.
    pub fn integrate(&self, x: &[[f32; 3]], v: &[[f32; 3]]) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        self.architecture.integrate(x, v)
    }

    fn fluid_features(&self, v_star: &[[f32; 3]], viscosity: Option<&[f32]>) -> Vec<f32> {
        let cf = self.architecture.fluid_channels();
        let mut f = Vec::with_capacity(v_star.len() * cf);
        for (i, v) in v_star.iter().enumerate() {
            f.extend_from_slice(&[1.0, v[0], v[1], v[2]]);
            if self.architecture.viscosity_input {
                f.push(viscosity.map_or(0.0, |nu| nu[i]) * VISCOSITY_FEATURE_SCALE);
            }
        }
        f
    }

    /// One step from positions `x` and velocities `v`; keeps a tape for backward when
    /// `record` is set.
    pub fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        viscosity: Option<&[f32]>,
        boundary: &BoundaryParticles,
        record: bool,
    ) -> StepOutput {
        let a = &self.architecture;
        let (x_star, v_star) = self.integrate(x, v);
        let n = x.len();
        let radius = a.conv_radius;
        let fluid_pairs = ConvPairs::search(&x_star, &x_star, radius, true);
        let boundary_pairs = boundary.pairs(&x_star, radius);
        let features0 = self.fluid_features(&v_star, viscosity);

        let w0 = a.layer0_width;
        let (f, b) = self.conv_params(&self.conv0_obstacle);
        let h_obs =
            self.conv0_obstacle
                .op
                .forward(&boundary_pairs, f, b, boundary.normals.as_flattened());
        let (f, b) = self.conv_params(&self.conv0_fluid);
        let h_fluid = self.conv0_fluid.op.forward(&fluid_pairs, f, b, &features0);
        let (w, b) = self.dense_params(&self.dense0);
        let h_dense = self.dense0.op.forward(w, b, &features0);
        let mut h = Vec::with_capacity(n * 3 * w0);
        for i in 0..n {
            h.extend_from_slice(&h_obs[i * w0..(i + 1) * w0]);
            h.extend_from_slice(&h_fluid[i * w0..(i + 1) * w0]);
            h.extend_from_slice(&h_dense[i * w0..(i + 1) * w0]);
        }
        let mut activations: [Vec<f32>; 3] = Default::default();
        for (k, slot) in activations.iter_mut().enumerate() {
            let act = relu(&h);
            let (f, b) = self.conv_params(&self.convs[k]);
            let mut out = self.convs[k].op.forward(&fluid_pairs, f, b, &act);
            let (w, b) = self.dense_params(&self.denses[k]);
            let dense = self.denses[k].op.forward(w, b, &act);
            for (o, d) in out.iter_mut().zip(&dense) {
                *o += d;
            }
            if self.convs[k].op.cin == self.convs[k].op.cout {
                for (o, p) in out.iter_mut().zip(&h) {
                    *o += p;
                }
            }
            *slot = act;
            h = out;
        }
        let scale = a.output_scale;
        let inv_dt = 1.0 / a.dt;
        let c = a.output_channels();
        let mut positions = Vec::with_capacity(n);
        let mut velocities = Vec::with_capacity(n);
        for i in 0..n {
            let p = [
                x_star[i][0] + scale * h[c * i],
                x_star[i][1] + scale * h[c * i + 1],
                x_star[i][2] + scale * h[c * i + 2],
            ];
            velocities.push([
                (p[0] - x[i][0]) * inv_dt,
                (p[1] - x[i][1]) * inv_dt,
                (p[2] - x[i][2]) * inv_dt,
            ]);
            positions.push(p);
        }
        let confidence: Option<Vec<(f32, bool)>> = a.confidence_output.then(|| {
            h.chunks(c)
                .map(|row| {
                    let s = row[3];
                    let inside = s.abs() < LOG_CONFIDENCE_LIMIT;
                    let s = s.clamp(-LOG_CONFIDENCE_LIMIT, LOG_CONFIDENCE_LIMIT);
                    // NaN stays NaN (clamp keeps it), for the callers' finiteness checks.
                    (s.exp(), inside)
                })
                .collect()
        });
        let out_confidence = confidence
            .as_ref()
            .map(|c| c.iter().map(|&(a, _)| a).collect());
        let (lists, tape) = if record {
            let tape = StepTape {
                fluid_pairs,
                boundary_pairs,
                features0,
                activations,
                confidence,
            };
            (None, Some(tape))
        } else {
            let lists = StepLists {
                radius,
                fluid: fluid_pairs.into_lists(),
                boundary: boundary_pairs.into_lists(),
            };
            (Some(lists), None)
        };
        StepOutput {
            positions,
            velocities,
            integrated: x_star,
            confidence: out_confidence,
            lists,
            tape,
        }
    }

    /// Backward through one step: `grad_x_new` is ∂L/∂x' (fold ∂L/∂v' in as
    /// ∂L/∂v'/dt first). Accumulates parameter gradients into `grad` and returns the
    /// gradients of the step's inputs v* (and x*, through the convolutions' geometry,
    /// when `want_positions`; the direct path x' = x* + Δx is the caller's).
    pub fn backward(
        &self,
        tape: &StepTape,
        boundary: &BoundaryParticles,
        grad_x_new: &[[f32; 3]],
        grad: &mut [f32],
        want_positions: bool,
    ) -> StepInputGradients {
        self.backward_with_confidence(tape, boundary, grad_x_new, None, grad, want_positions)
    }

    /// [`Self::backward`] with ∂L/∂a_i of the step's confidences as well (ignored by a
    /// network without a confidence output).
    pub fn backward_with_confidence(
        &self,
        tape: &StepTape,
        boundary: &BoundaryParticles,
        grad_x_new: &[[f32; 3]],
        grad_confidence: Option<&[f32]>,
        grad: &mut [f32],
        want_positions: bool,
    ) -> StepInputGradients {
        self.backward_impl(
            tape,
            boundary,
            grad_x_new,
            grad_confidence,
            grad,
            want_positions,
            true,
        )
    }

    /// [`Self::backward`] for the parameter gradients only (the first step of a rollout,
    /// whose inputs are data): skips the transposed convolution of the first fluid layer.
    pub fn backward_parameters(
        &self,
        tape: &StepTape,
        boundary: &BoundaryParticles,
        grad_x_new: &[[f32; 3]],
        grad_confidence: Option<&[f32]>,
        grad: &mut [f32],
    ) {
        self.backward_impl(
            tape,
            boundary,
            grad_x_new,
            grad_confidence,
            grad,
            false,
            false,
        );
    }

    #[allow(clippy::too_many_arguments)]
    fn backward_impl(
        &self,
        tape: &StepTape,
        boundary: &BoundaryParticles,
        grad_x_new: &[[f32; 3]],
        grad_confidence: Option<&[f32]>,
        grad: &mut [f32],
        want_positions: bool,
        want_inputs: bool,
    ) -> StepInputGradients {
        let a = &self.architecture;
        let n = grad_x_new.len();
        let scale = a.output_scale;
        let c = a.output_channels();
        let mut dh: Vec<f32> = Vec::with_capacity(n * c);
        for (i, g) in grad_x_new.iter().enumerate() {
            dh.extend_from_slice(&[g[0] * scale, g[1] * scale, g[2] * scale]);
            if let Some(conf) = &tape.confidence {
                // a = exp(s): ∂L/∂s = a·∂L/∂a, 0 where s was clamped.
                let (a_i, inside) = conf[i];
                let d = grad_confidence.map_or(0.0, |g| g[i]);
                dh.push(if inside { a_i * d } else { 0.0 });
            }
        }
        let mut pos_grad = want_positions.then(|| vec![[0.0f32; 3]; n]);
        let add_pos = |acc: &mut Option<Vec<[f32; 3]>>, g: &crate::conv::ConvInputGradients| {
            if let Some(acc) = acc.as_mut() {
                for grads in [&g.out_positions, &g.in_positions].into_iter().flatten() {
                    for (a, d) in acc.iter_mut().zip(grads) {
                        for k in 0..3 {
                            a[k] += d[k];
                        }
                    }
                }
            }
        };
        for k in (0..3).rev() {
            let act = &tape.activations[k];
            let conv = self.convs[k];
            let dense = self.denses[k];
            let (filter, _) = self.conv_params(&conv);
            let (weight, _) = self.dense_params(&dense);
            let (gf, gb) = split_two(
                grad,
                conv.filter,
                conv.op.filter_len(),
                conv.bias,
                conv.op.cout,
            );
            let conv_grads = conv.op.backward(
                &tape.fluid_pairs,
                filter,
                act,
                &dh,
                gf,
                gb,
                true,
                want_positions,
            );
            add_pos(&mut pos_grad, &conv_grads);
            let (gw, gb) = split_two(
                grad,
                dense.weight,
                dense.op.cin * dense.op.cout,
                dense.bias,
                dense.op.cout,
            );
            let mut d_act = dense.op.backward(weight, act, &dh, gw, gb);
            for (d, c) in d_act
                .iter_mut()
                .zip(conv_grads.features.unwrap_or_default())
            {
                *d += c;
            }
            // act = relu(h_prev): gradient passes where act > 0.
            let mut dh_prev: Vec<f32> = d_act
                .iter()
                .zip(act)
                .map(|(d, &x)| if x > 0.0 { *d } else { 0.0 })
                .collect();
            if conv.op.cin == conv.op.cout {
                for (d, r) in dh_prev.iter_mut().zip(&dh) {
                    *d += r;
                }
            }
            dh = dh_prev;
        }
        // Layer 0: split the 96 channels into the three branches.
        let w0 = a.layer0_width;
        let mut d_obs = Vec::with_capacity(n * w0);
        let mut d_fluid = Vec::with_capacity(n * w0);
        let mut d_dense = Vec::with_capacity(n * w0);
        for row in dh.chunks(3 * w0) {
            d_obs.extend_from_slice(&row[..w0]);
            d_fluid.extend_from_slice(&row[w0..2 * w0]);
            d_dense.extend_from_slice(&row[2 * w0..]);
        }
        let s = self.conv0_obstacle;
        let (filter, _) = self.conv_params(&s);
        let (gf, gb) = split_two(grad, s.filter, s.op.filter_len(), s.bias, s.op.cout);
        let obs = s.op.backward(
            &tape.boundary_pairs,
            filter,
            boundary.normals.as_flattened(),
            &d_obs,
            gf,
            gb,
            false,
            want_positions,
        );
        if let (Some(acc), Some(g)) = (pos_grad.as_mut(), obs.out_positions.as_ref()) {
            for (a, d) in acc.iter_mut().zip(g) {
                for k in 0..3 {
                    a[k] += d[k];
                }
            }
        }
        let s = self.conv0_fluid;
        let (filter, _) = self.conv_params(&s);
        let (gf, gb) = split_two(grad, s.filter, s.op.filter_len(), s.bias, s.op.cout);
        let fl = s.op.backward(
            &tape.fluid_pairs,
            filter,
            &tape.features0,
            &d_fluid,
            gf,
            gb,
            want_inputs,
            want_positions,
        );
        add_pos(&mut pos_grad, &fl);
        let d = self.dense0;
        let (weight, _) = self.dense_params(&d);
        let (gw, gb) = split_two(grad, d.weight, d.op.cin * d.op.cout, d.bias, d.op.cout);
        let mut d_feat = d.op.backward(weight, &tape.features0, &d_dense, gw, gb);
        for (x, y) in d_feat.iter_mut().zip(fl.features.unwrap_or_default()) {
            *x += y;
        }
        let cf = a.fluid_channels();
        let velocities = if want_inputs {
            d_feat.chunks(cf).map(|f| [f[1], f[2], f[3]]).collect()
        } else {
            Vec::new()
        };
        StepInputGradients {
            velocities,
            positions: pos_grad,
        }
    }
}

/// Two disjoint mutable ranges of `v` (`a` before `b`).
fn split_two(
    v: &mut [f32],
    a: usize,
    a_len: usize,
    b: usize,
    b_len: usize,
) -> (&mut [f32], &mut [f32]) {
    assert!(a + a_len <= b);
    let (lo, hi) = v.split_at_mut(b);
    (&mut lo[a..a + a_len], &mut hi[..b_len])
}

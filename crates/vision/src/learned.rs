//! The learned monocular reconstruction (the paper's §4.2, eq. 12–14): a small network that
//! predicts, for every fluid pixel, the planar depth of the liquid's middle along the pixel's
//! ray (halfway between where the ray enters and leaves the liquid). The map it predicts is
//! the per-pixel mid-plane of silhouette inflation ([`crate::reconstruct::DepthPrior`]): the
//! thickness stays inflation's, the placement in depth is learned.
//!
//! **Why this representation.** A per-pixel network over a few features trains in seconds on
//! 2 CPU cores and needs no GPU; an image-to-point-cloud network (PSGN-style) would need
//! days here. Silhouette inflation fails mostly through placement in depth: it puts every
//! body on one plane at the look-at depth, wherever it has splashed to. (A first version
//! predicted the visible surface for the depth-given path instead, and lost to inflation on
//! every tune clip of `bench/pathtraced`.)
//!
//! **Inputs** (per pixel of the mask): the distance to the silhouette's edge over the
//! component's largest (D/R), the component's angular size, where the pixel's ray enters and
//! leaves the container and meets its floor (relative to the look-at depth), the pixel's
//! place in its component's bounding box, the ray's elevation, the frame's brightness and
//! inflation's half-thickness there.
//! **Output**: a fraction σ ∈ (0, 1) of the way from where the ray enters the container to
//! where it leaves it (or meets the floor): the predicted middle is always inside the
//! container. The network's output is added to the logit of the look-at depth (inflation's
//! mid-plane) on that range, so it learns a correction to inflation, and an untrained
//! network reconstructs almost as inflation does.
//!
//! **Training** ([`train`]): eq. 14, L = L_CD + α·L_Orth with α = 100. L_CD is eq. 13 between
//! the predicted mid-surface (the mask's pixels back-projected at the predicted depth) and
//! the true one ([`mid_depth_map`] of the true particles), in units of the particle spacing
//! (2r)². L_Orth is eq. 12 over the network's hidden feature maps U_i (pixels × channels,
//! scaled by 1/√n): the mean squared entry of U_iᵀU_i − I. Gradients are exact (hand-written backpropagation,
//! checked against finite differences in the tests); the nearest neighbours of eq. 13 are
//! held fixed within a step, as usual for Chamfer training. Adam, one frame per step.
//!
//! The weights ship inside the binary ([`DEFAULT_MODEL`]); `rivulet train-recon` retrains.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::camera::View;
use crate::images::DepthMap;
use crate::metrics::KdTree;
use crate::mlp::{
    backward, dense, forward, glorot, read_model, write_model, Activations, Adam, ModelKind, Shapes,
};
use crate::reconstruct::Silhouette;
use crate::VisionError;
use glam::Vec3;
use image::{GrayImage, RgbImage};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Inputs per pixel.
pub const FEATURES: usize = 10;
/// Channels of each of the two hidden layers.
pub const HIDDEN: usize = 32;
/// eq. 14's α.
pub const ORTH_WEIGHT: f32 = 100.0;
/// The model shipped in the binary (`models/recon_depth.safetensors`).
pub static DEFAULT_MODEL: &[u8] = include_bytes!("../../../models/recon_depth.safetensors");
/// The file's `format` metadata; a file without it, or with another, is refused.
pub const MODEL_FORMAT: &str = "rivulet-recon-mid-1";
const DEPTH_MODEL: ModelKind = ModelKind {
    format: MODEL_FORMAT,
    what: "a reconstruction depth model",
};

/// The per-pixel depth network: FEATURES → HIDDEN → HIDDEN → 1, tanh, sigmoid output.
#[derive(Clone, PartialEq)]
pub struct DepthNet {
    /// Row-major (out × in) weights and biases of the three layers.
    pub w: [Vec<f32>; 3],
    pub b: [Vec<f32>; 3],
    /// Training provenance, kept in the file's metadata.
    pub metadata: BTreeMap<String, String>,
}

/// Short, so that a reconstruction's recorded parameters stay readable: a digest of the
/// weights (FNV-1a over their bits) stands for them.
impl std::fmt::Debug for DepthNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let h = crate::mlp::digest(self.w.iter().chain(&self.b));
        write!(f, "DepthNet({h:016x})")
    }
}

const SHAPES: Shapes = [(HIDDEN, FEATURES), (HIDDEN, HIDDEN), (1, HIDDEN)];

/// One fluid pixel's inputs and the depth range its ray spends inside the container.
#[derive(Clone, Debug)]
pub struct PixelInputs {
    pub x: u32,
    pub y: u32,
    pub features: [f32; FEATURES],
    /// Planar depths where the ray enters the container and leaves it (or meets the floor).
    pub z_in: f32,
    pub z_out: f32,
    /// The logit of the look-at depth (inflation's mid-plane) within [z_in, z_out]: the
    /// network predicts a correction to it.
    pub prior_logit: f32,
}

/// The scene geometry the features need: the container's inside, if known.
#[derive(Clone, Copy, Debug)]
pub struct Geometry {
    pub view: View,
    pub bounds: Option<(Vec3, Vec3)>,
    /// The look-at depth: the scale of every depth feature.
    pub reference_depth: f32,
}

impl Geometry {
    /// The geometry a reconstruction with `recon` works in: its container and mid-plane.
    pub fn of_reconstruction(view: View, recon: &crate::reconstruct::ReconstructOptions) -> Self {
        Geometry {
            view,
            bounds: recon.bounds,
            reference_depth: recon.mid_depth,
        }
    }
}

/// The planar depths [t0, t1] over which a pixel's ray is inside the box, if it meets it.
fn ray_box(view: &View, u: f32, v: f32, lo: Vec3, hi: Vec3) -> Option<(f32, f32)> {
    // `ray` advances planar depth by 1 per unit step.
    let d = view.ray(u, v);
    let (mut t0, mut t1) = (0.0f32, f32::INFINITY);
    for k in 0..3 {
        let (o, dk) = (view.eye[k], d[k]);
        if dk.abs() < 1e-9 {
            if o < lo[k] || o > hi[k] {
                return None;
            }
            continue;
        }
        let (a, b) = ((lo[k] - o) / dk, (hi[k] - o) / dk);
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    (t1 > t0).then_some((t0, t1))
}

/// The inputs of every fluid pixel of `mask` (non-zero = fluid) in `frame`.
pub fn pixel_inputs(frame: &RgbImage, mask: &GrayImage, g: &Geometry) -> Vec<PixelInputs> {
    let w = mask.width();
    let sil = Silhouette::of(mask);
    // Per component: bounding box.
    let mut bbox: Vec<(u32, u32, u32, u32)> = vec![(u32::MAX, 0, u32::MAX, 0); sil.radius.len()];
    for (i, &l) in sil.labels.iter().enumerate() {
        if l > 0 {
            let (x, y) = (i as u32 % w, i as u32 / w);
            let c = &mut bbox[l as usize - 1];
            *c = (c.0.min(x), c.1.max(x), c.2.min(y), c.3.max(y));
        }
    }
    let zr = g.reference_depth.max(1e-3);
    let half_thickness = sil.half_thickness();
    let rel = |z: f32| ((z - zr) / zr).clamp(-1.0, 1.0);
    let mut out = Vec::new();
    for (i, &l) in sil.labels.iter().enumerate() {
        if l == 0 {
            continue;
        }
        let (x, y) = (i as u32 % w, i as u32 / w);
        let (x0, x1, y0, y1) = bbox[l as usize - 1];
        // The features keep the distances between pixel centres (D + ½, R + ½).
        let rmax = sil.radius[l as usize - 1] + 0.5;
        let (u, v) = (x as f32 + 0.5, y as f32 + 0.5);
        let (z_in, z_out, z_exit) = match g.bounds {
            Some((lo, hi)) => {
                let Some((t0, t1)) = ray_box(&g.view, u, v, lo, hi) else {
                    continue;
                };
                // The floor is the box's bottom: where a downward ray leaves it there.
                (t0.max(1e-3), t1, t1)
            }
            None => (0.5 * zr, 2.0 * zr, 2.0 * zr),
        };
        let dir = g.view.ray(u, v).normalize();
        let floor = match g.bounds {
            Some((lo, _)) if dir.y < -1e-6 => {
                let t = (lo.y - g.view.eye.y) / g.view.ray(u, v).y;
                rel(t)
            }
            _ => 1.0,
        };
        let d = sil.distance[i] + 0.5;
        let half = half_thickness[i] * zr / g.view.focal;
        let z_out = z_out.max(z_in + 1e-3);
        let frac = ((zr - z_in) / (z_out - z_in)).clamp(0.02, 0.98);
        let p = frame.get_pixel(x, y).0;
        let grey = (p[0] as f32 + p[1] as f32 + p[2] as f32) / (3.0 * 255.0);
        let features = [
            d / rmax.max(1.0),
            10.0 * rmax / g.view.focal,
            rel(z_in),
            rel(z_exit),
            floor,
            (y - y0) as f32 / (y1 - y0 + 1) as f32 - 0.5,
            (x - x0) as f32 / (x1 - x0 + 1) as f32 - 0.5,
            dir.y,
            grey - 0.5,
            (half / zr).min(1.0),
        ];
        out.push(PixelInputs {
            x,
            y,
            features,
            z_in,
            z_out,
            prior_logit: (frac / (1.0 - frac)).ln(),
        });
    }
    out
}

/// One forward pass over n pixels.
struct Pass {
    a: Activations,
    /// The output fraction σ per pixel.
    s: Vec<f32>,
}

impl DepthNet {
    /// Glorot-uniform weights, zero biases.
    pub fn new(seed: u64) -> DepthNet {
        let (w, b) = glorot(&SHAPES, seed);
        DepthNet {
            w,
            b,
            metadata: BTreeMap::new(),
        }
    }

    fn forward(&self, x: &[f32], prior: &[f32], n: usize) -> Pass {
        let a = forward(x, n, (&self.w, &self.b), &SHAPES, dense);
        let s = a
            .out
            .iter()
            .zip(prior)
            .map(|(v, p)| 1.0 / (1.0 + (-(v + p)).exp()))
            .collect();
        Pass { a, s }
    }

    /// The predicted planar depth of each pixel's fluid middle.
    pub fn predict(&self, pixels: &[PixelInputs]) -> Vec<f32> {
        let x: Vec<f32> = pixels.iter().flat_map(|p| p.features).collect();
        let prior: Vec<f32> = pixels.iter().map(|p| p.prior_logit).collect();
        let pass = self.forward(&x, &prior, pixels.len());
        pixels
            .iter()
            .zip(&pass.s)
            .map(|(p, s)| p.z_in + s * (p.z_out - p.z_in))
            .collect()
    }

    /// The predicted mid-surface map of a frame on the mask's pixels, 0 ("unknown")
    /// elsewhere.
    pub fn depth_map(&self, frame: &RgbImage, mask: &GrayImage, g: &Geometry) -> DepthMap {
        let (w, h) = mask.dimensions();
        let pixels = pixel_inputs(frame, mask, g);
        let z = self.predict(&pixels);
        let mut out = DepthMap {
            width: w,
            height: h,
            z: vec![0.0; (w * h) as usize],
        };
        for (p, z) in pixels.iter().zip(z) {
            out.z[(p.y * w + p.x) as usize] = z;
        }
        out
    }

    /// Reads a model file; errors name it and say what is wrong (not a safetensors file,
    /// another format or architecture, a missing or misshapen tensor, a non-finite weight).
    pub fn load(path: &Path) -> Result<DepthNet, VisionError> {
        let bytes = std::fs::read(path).map_err(|e| VisionError::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// [`DepthNet::load`] on bytes in memory; `path` names them in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<DepthNet, VisionError> {
        let names: Vec<(String, usize)> = SHAPES
            .iter()
            .enumerate()
            .flat_map(|(k, (o, i))| [(format!("w{k}"), o * i), (format!("b{k}"), *o)])
            .collect();
        let (mut tensors, metadata) = read_model(bytes, path, &DEPTH_MODEL, &names)?;
        let mut net = DepthNet::new(0);
        for k in (0..3).rev() {
            net.b[k] = tensors.pop().expect("one tensor per name");
            net.w[k] = tensors.pop().expect("one tensor per name");
        }
        net.metadata = metadata;
        Ok(net)
    }

    /// The model named `name`: `default` (the one shipped in the binary, unless a file of
    /// that name exists) or a file written by `train-recon`.
    pub fn by_name(name: &str) -> Result<DepthNet, VisionError> {
        if name == "default" && !Path::new(name).exists() {
            return Ok(Self::shipped());
        }
        Self::load(Path::new(name))
    }

    /// The model shipped in the binary.
    pub fn shipped() -> DepthNet {
        Self::from_bytes(DEFAULT_MODEL, Path::new("builtin:recon_depth"))
            .expect("the shipped reconstruction model is valid")
    }

    /// Writes the model (with its metadata) atomically.
    pub fn save(&self, path: &Path) -> Result<(), VisionError> {
        let tensors: Vec<(String, &[f32], Vec<usize>)> = (0..3)
            .flat_map(|k| {
                let (o, i) = SHAPES[k];
                [
                    (format!("w{k}"), &self.w[k][..], vec![o, i]),
                    (format!("b{k}"), &self.b[k][..], vec![o]),
                ]
            })
            .collect();
        write_model(path, &DEPTH_MODEL, &self.metadata, &tensors)
    }
}

/// The true mid-surface of particles of radius `r`: per pixel, halfway between the nearest
/// and the farthest sphere surface along its ray (planar depths); 0 where no particle is
/// seen. Spheres are splatted as the renderer splats them.
pub fn mid_depth_map(view: &View, particles: &[Vec3], r: f32, (w, h): (u32, u32)) -> DepthMap {
    let mut near = vec![f32::INFINITY; (w * h) as usize];
    let mut far = vec![0.0f32; (w * h) as usize];
    for p in particles {
        let Some((u, v, z)) = view.project(*p) else {
            continue;
        };
        if z <= r {
            continue;
        }
        let rp = view.focal * r / z;
        let (x0, x1) = (
            (u - rp).floor().max(0.0),
            (u + rp).ceil().min(w as f32 - 1.0),
        );
        let (y0, y1) = (
            (v - rp).floor().max(0.0),
            (v + rp).ceil().min(h as f32 - 1.0),
        );
        if x1 < x0 || y1 < y0 {
            continue;
        }
        for y in y0 as u32..=y1 as u32 {
            for x in x0 as u32..=x1 as u32 {
                let (du, dv) = ((x as f32 + 0.5 - u) / rp, (y as f32 + 0.5 - v) / rp);
                let d2 = du * du + dv * dv;
                if d2 > 1.0 {
                    continue;
                }
                let dz = r * (1.0 - d2).sqrt();
                let i = (y * w + x) as usize;
                near[i] = near[i].min(z - dz);
                far[i] = far[i].max(z + dz);
            }
        }
    }
    DepthMap {
        width: w,
        height: h,
        z: near
            .iter()
            .zip(&far)
            .map(|(a, b)| if a.is_finite() { 0.5 * (a + b) } else { 0.0 })
            .collect(),
    }
}

/// One training frame: its fluid pixels and the true mid-surface.
pub struct TrainingFrame {
    pub view: View,
    pub pixels: Vec<PixelInputs>,
    /// The true planar depth of each pixel's fluid middle.
    pub true_depth: Vec<f32>,
    /// The particle spacing 2r: eq. 13 is measured in its square.
    pub spacing: f32,
}

impl TrainingFrame {
    /// A frame's training pixels: those of the true mask with a true mid-surface depth
    /// (`target`, e.g. [`mid_depth_map`]) inside the container, every `stride`-th in each
    /// direction.
    pub fn new(
        frame: &RgbImage,
        mask: &GrayImage,
        target: &DepthMap,
        g: &Geometry,
        spacing: f32,
        stride: u32,
    ) -> TrainingFrame {
        let mut pixels = Vec::new();
        let mut true_depth = Vec::new();
        for p in pixel_inputs(frame, mask, g) {
            let z = target.at(p.x, p.y);
            if p.x % stride == 0 && p.y % stride == 0 && z > p.z_in && z < p.z_out {
                true_depth.push(z);
                pixels.push(p);
            }
        }
        TrainingFrame {
            view: g.view,
            pixels,
            true_depth,
            spacing,
        }
    }

    fn points(&self, z: &[f32]) -> Vec<Vec3> {
        self.pixels
            .iter()
            .zip(z)
            .map(|(p, z)| self.view.unproject(p.x as f32 + 0.5, p.y as f32 + 0.5, *z))
            .collect()
    }
}

/// eq. 14 on one frame, and its gradient with respect to every weight (same layout as
/// the net's), with eq. 13's nearest neighbours fixed at the current prediction.
pub struct LossAndGradient {
    pub chamfer: f64,
    pub orth: f64,
    pub gw: [Vec<f32>; 3],
    pub gb: [Vec<f32>; 3],
}

/// eq. 12 on one feature map (n × c, row-major): the mean squared entry of UᵀU − I with
/// U = H/√n, and its gradient with respect to H.
fn orthogonality(h: &[f32], n: usize, c: usize) -> (f64, Vec<f32>) {
    let mut g64 = vec![0.0f64; c * c];
    for r in 0..n {
        let row = &h[r * c..(r + 1) * c];
        for a in 0..c {
            for b in 0..c {
                g64[a * c + b] += row[a] as f64 * row[b] as f64;
            }
        }
    }
    for a in 0..c {
        for b in 0..c {
            g64[a * c + b] = g64[a * c + b] / n as f64 - if a == b { 1.0 } else { 0.0 };
        }
    }
    let loss = g64.iter().map(|v| v * v).sum::<f64>() / (c * c) as f64;
    let g: Vec<f32> = g64.iter().map(|v| *v as f32).collect();
    // d/dH of Σ G² / c², G = HᵀH/n − I: 4·H·G / (n·c²).
    let k = 4.0 / (n * c * c) as f32;
    let mut dh = vec![0.0f32; n * c];
    for r in 0..n {
        for a in 0..c {
            dh[r * c + a] = k * (0..c).map(|b| h[r * c + b] * g[b * c + a]).sum::<f32>();
        }
    }
    (loss, dh)
}

impl DepthNet {
    /// eq. 14 on `frame` and its gradient (see [`LossAndGradient`]).
    pub fn loss_and_gradient(&self, frame: &TrainingFrame, orth_weight: f32) -> LossAndGradient {
        self.loss_with_pairs(frame, orth_weight, None).0
    }

    /// [`DepthNet::loss_and_gradient`] with eq. 13's nearest neighbours given (prediction →
    /// truth, truth → prediction) instead of searched; returns the pairs used.
    fn loss_with_pairs(
        &self,
        frame: &TrainingFrame,
        orth_weight: f32,
        pairs: Option<&(Vec<usize>, Vec<usize>)>,
    ) -> (LossAndGradient, (Vec<usize>, Vec<usize>)) {
        let n = frame.pixels.len();
        let x: Vec<f32> = frame.pixels.iter().flat_map(|p| p.features).collect();
        let prior: Vec<f32> = frame.pixels.iter().map(|p| p.prior_logit).collect();
        let pass = self.forward(&x, &prior, n);
        let z: Vec<f32> = frame
            .pixels
            .iter()
            .zip(&pass.s)
            .map(|(p, s)| p.z_in + s * (p.z_out - p.z_in))
            .collect();
        let pred = frame.points(&z);
        let truth = frame.points(&frame.true_depth);
        let unit = frame.spacing * frame.spacing;
        // eq. 13 both ways, with the gradient on the predicted points.
        let mut grad_p = vec![Vec3::ZERO; n];
        let mut chamfer = 0.0f64;
        let used = match pairs {
            Some(p) => p.clone(),
            None if n > 0 => {
                let (tt, tp) = (KdTree::new(&truth), KdTree::new(&pred));
                (
                    pred.iter().map(|p| tt.nearest_one(*p).0).collect(),
                    truth.iter().map(|q| tp.nearest_one(*q).0).collect(),
                )
            }
            None => (Vec::new(), Vec::new()),
        };
        for (i, &j) in used.0.iter().enumerate() {
            let d = pred[i] - truth[j];
            chamfer += d.length_squared() as f64 / (n as f64 * unit as f64);
            grad_p[i] += 2.0 * d / (n as f32 * unit);
        }
        for (q, &j) in truth.iter().zip(&used.1) {
            let d = pred[j] - *q;
            chamfer += d.length_squared() as f64 / (n as f64 * unit as f64);
            grad_p[j] += 2.0 * d / (n as f32 * unit);
        }
        // Through p = unproject(u, v, z) = eye + z·ray, z = z_in + σ(o)(z_out − z_in).
        let d_o: Vec<f32> = (0..n)
            .map(|i| {
                let px = &frame.pixels[i];
                let ray = frame.view.ray(px.x as f32 + 0.5, px.y as f32 + 0.5);
                let s = pass.s[i];
                grad_p[i].dot(ray) * (px.z_out - px.z_in) * s * (1.0 - s)
            })
            .collect();
        // eq. 12 on both hidden feature maps, added to their gradients.
        let (orth1, o1) = orthogonality(&pass.a.h1, n, HIDDEN);
        let (orth2, o2) = orthogonality(&pass.a.h2, n, HIDDEN);
        let scaled = |o: Vec<f32>| -> Vec<f32> { o.iter().map(|v| orth_weight * v).collect() };
        let (e1, e2) = (scaled(o1), scaled(o2));
        let (gw, gb) = backward(
            &x,
            &pass.a,
            &d_o,
            n,
            &self.w,
            &SHAPES,
            [Some(&e1), Some(&e2)],
        );
        (
            LossAndGradient {
                chamfer,
                orth: orth1 + orth2,
                gw,
                gb,
            },
            used,
        )
    }
}

/// How [`train`] runs.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub iterations: usize,
    pub learning_rate: f32,
    pub seed: u64,
    pub orth_weight: f32,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            iterations: 3000,
            learning_rate: 3e-3,
            seed: 0,
            orth_weight: ORTH_WEIGHT,
        }
    }
}

/// One line of the training log.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainLog {
    pub iteration: usize,
    /// Means over the iterations since the last line.
    pub chamfer: f32,
    pub orth: f32,
}

/// Trains a fresh network with Adam on `frames`, one random frame per step; `tick` is
/// called after every step with the log line when one is due (every 100 steps).
pub fn train(
    frames: &[TrainingFrame],
    opts: &TrainOptions,
    mut tick: impl FnMut(usize, Option<&TrainLog>),
) -> Result<(DepthNet, Vec<TrainLog>), VisionError> {
    let usable: Vec<&TrainingFrame> = frames.iter().filter(|f| f.pixels.len() >= 8).collect();
    if usable.is_empty() {
        return Err(VisionError::Invalid {
            path: PathBuf::from("training frames"),
            message: "no frame has fluid pixels with a true depth inside the container".into(),
        });
    }
    let mut net = DepthNet::new(opts.seed);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5eed);
    let mut adam = Adam::new(
        opts.learning_rate,
        SHAPES.iter().flat_map(|(o, i)| [o * i, *o]),
    );
    let mut log = Vec::new();
    let (mut sum_cd, mut sum_orth, mut count) = (0.0f64, 0.0f64, 0usize);
    for it in 1..=opts.iterations {
        let f = usable[rng.random_range(0..usable.len())];
        let g = net.loss_and_gradient(f, opts.orth_weight);
        if !(g.chamfer.is_finite() && g.orth.is_finite()) {
            return Err(VisionError::Invalid {
                path: PathBuf::from("training"),
                message: format!("the loss became non-finite at iteration {it}"),
            });
        }
        sum_cd += g.chamfer;
        sum_orth += g.orth;
        count += 1;
        adam.update_layers((&mut net.w, &mut net.b), (&g.gw, &g.gb));
        let line = (it % 100 == 0 || it == opts.iterations).then(|| {
            let l = TrainLog {
                iteration: it,
                chamfer: (sum_cd / count as f64) as f32,
                orth: (sum_orth / count as f64) as f32,
            };
            (sum_cd, sum_orth, count) = (0.0, 0.0, 0);
            l
        });
        tick(it, line.as_ref());
        if let Some(l) = line {
            log.push(l);
        }
    }
    Ok((net, log))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::test_camera;
    use image::Luma;
    use safetensors::tensor::{Dtype, TensorView};

    /// A frame with a disc of fluid whose true depth varies across it.
    fn toy_frame() -> TrainingFrame {
        let cam = test_camera(40, 30);
        let view = cam.view();
        let mask = GrayImage::from_fn(40, 30, |x, y| {
            let (dx, dy) = (x as f32 - 20.0, y as f32 - 15.0);
            Luma([if dx * dx + dy * dy < 64.0 { 255 } else { 0 }])
        });
        let frame = RgbImage::from_pixel(40, 30, image::Rgb([90, 120, 200]));
        let g = Geometry {
            view,
            bounds: Some((Vec3::splat(-1.0), Vec3::splat(1.0))),
            reference_depth: 3.0,
        };
        let depth = DepthMap {
            width: 40,
            height: 30,
            z: (0..1200).map(|i| 2.6 + 0.01 * (i % 40) as f32).collect(),
        };
        TrainingFrame::new(&frame, &mask, &depth, &g, 0.05, 1)
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        let frame = toy_frame();
        assert!(frame.pixels.len() > 100);
        let net = DepthNet::new(4);
        let (g, pairs) = net.loss_with_pairs(&frame, ORTH_WEIGHT, None);
        // The gradient is exact with eq. 13's nearest neighbours held fixed (as training
        // holds them within a step): the differences hold them fixed too.
        let loss = |n: &DepthNet| {
            let l = n.loss_with_pairs(&frame, ORTH_WEIGHT, Some(&pairs)).0;
            l.chamfer + ORTH_WEIGHT as f64 * l.orth
        };
        // Central differences on a spread of weights of every layer.
        crate::mlp::gradient_check::assert_matches(
            (&net.w, &net.b),
            (&g.gw, &g.gb),
            |w, b| {
                loss(&DepthNet {
                    w: w.clone(),
                    b: b.clone(),
                    metadata: BTreeMap::new(),
                })
            },
            &[(0, 3), (0, 100), (1, 17), (1, 900), (2, 5), (2, 31)],
            &[(0, 7), (1, 2), (2, 0)],
            1e-4,
        );
    }

    #[test]
    fn training_lowers_the_chamfer_distance_of_a_toy_frame() {
        let frame = toy_frame();
        let before = DepthNet::new(0).loss_and_gradient(&frame, 0.0).chamfer;
        let (net, log) = train(
            std::slice::from_ref(&frame),
            &TrainOptions {
                iterations: 300,
                ..Default::default()
            },
            |_, _| {},
        )
        .unwrap();
        let after = net.loss_and_gradient(&frame, 0.0).chamfer;
        assert!(after < 0.2 * before, "before {before}, after {after}");
        assert_eq!(log.last().unwrap().iteration, 300);
    }

    #[test]
    fn the_mid_surface_of_a_ball_is_its_centre_depth() {
        // Large enough that the far spheres still cover pixel centres (radius ≈ 2.5 px).
        let cam = test_camera(400, 300);
        let view = cam.view();
        // A ball of radius 0.3 at the origin, on the 2r lattice of r = 0.02.
        let mut pts = Vec::new();
        for i in -8..=8 {
            for j in -8..=8 {
                for k in -8..=8 {
                    let p = Vec3::new(i as f32, j as f32, k as f32) * 0.04;
                    if p.length() <= 0.3 {
                        pts.push(p);
                    }
                }
            }
        }
        let m = mid_depth_map(&view, &pts, 0.02, (400, 300));
        let (u, v, z) = view.project(Vec3::ZERO).unwrap();
        let centre = m.at(u as u32, v as u32);
        assert!((centre - z).abs() < 0.03, "mid {centre}, centre depth {z}");
        assert_eq!(m.at(0, 0), 0.0);
    }

    #[test]
    fn models_round_trip_and_other_files_are_refused_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let mut net = DepthNet::new(9);
        net.metadata.insert("iterations".into(), "5".into());
        net.save(&path).unwrap();
        let back = DepthNet::load(&path).unwrap();
        assert_eq!(back.w, net.w);
        assert_eq!(
            back.metadata.get("iterations").map(String::as_str),
            Some("5")
        );
        // Another architecture: the first layer's weights of the wrong size.
        let other = dir.path().join("other.safetensors");
        let data: Vec<u8> = vec![0; 4 * 6];
        let view = TensorView::new(Dtype::F32, vec![2, 3], &data).unwrap();
        let meta = std::collections::HashMap::from([("format".into(), MODEL_FORMAT.into())]);
        std::fs::write(
            &other,
            safetensors::serialize([("w0", view)], Some(meta)).unwrap(),
        )
        .unwrap();
        let e = DepthNet::load(&other).unwrap_err().to_string();
        assert!(
            e.contains("other.safetensors") && e.contains("another architecture"),
            "{e}"
        );
        let junk = dir.path().join("junk.safetensors");
        std::fs::write(&junk, b"not a model").unwrap();
        let e = DepthNet::load(&junk).unwrap_err().to_string();
        assert!(
            e.contains("junk.safetensors") && e.contains("not a safetensors"),
            "{e}"
        );
        // A CConv model (no reconstruction format) is refused by name.
        let cconv = dir.path().join("cconv.safetensors");
        let view = TensorView::new(Dtype::F32, vec![2, 3], &data).unwrap();
        std::fs::write(
            &cconv,
            safetensors::serialize([("w0", view)], None).unwrap(),
        )
        .unwrap();
        let e = DepthNet::load(&cconv).unwrap_err().to_string();
        assert!(e.contains("not a reconstruction depth model"), "{e}");
        assert!(DepthNet::shipped().w[0].len() == HIDDEN * FEATURES);
    }
}

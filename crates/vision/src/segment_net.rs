//! The learned segmenter ([`crate::segment::SegmentMethod::Learned`]): a per-pixel network
//! that gives the probability that a pixel shows liquid, from how the frame differs from the
//! clean plate around it. The hand-made cues of [`crate::segment::structure_difference`]
//! (colour difference, drop of local correlation, new contrast, shadows) are fixed
//! thresholds; here the same kind of evidence, at several scales, is weighed by training on
//! path-traced footage with true masks.
//!
//! **Inputs** ([`pixel_features`], [`FEATURES`] per pixel): the signed difference of each
//! channel and the colour distance; the log ratio of each channel (a shadow darkens all three
//! alike); at three window sizes (3×3, 7×7, 15×15) the local normalised cross-correlation of
//! frame and plate (weighted by how textured the plate is), the change of local contrast,
//! the plate's own contrast and the mean colour distance; the mean colour distance over
//! 31×31; the Sobel gradient of the frame minus the plate's, and its means over 7×7 and 15×15.
//! The inputs are standardised by the mean and scale of the training samples, stored in the
//! model.
//!
//! **Network**: FEATURES → 32 → 32 → 1, tanh, sigmoid; 1,857 weights. **Training**
//! ([`train`]): binary cross-entropy on pixels drawn in equal numbers from the liquid and the
//! rest of each training frame, Adam, minibatches of [`TrainOptions::batch`]; gradients are
//! exact (hand-written, checked against finite differences in the tests).
//!
//! The weights ship inside the binary ([`DEFAULT_MODEL`]); `rivulet train-segment` retrains.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::{GrayImage, RgbImage};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::mlp::{
    backward, dense_gemm, forward, glorot, read_model, write_model, Activations, Adam, LossLog,
    ModelKind, Shapes,
};
use crate::segment::box_means;
use crate::VisionError;

/// Inputs per pixel.
pub const FEATURES: usize = 23;
/// Channels of each of the two hidden layers.
pub const HIDDEN: usize = 32;
/// The model shipped in the binary (`models/segment.safetensors`).
pub static DEFAULT_MODEL: &[u8] = include_bytes!("../../../models/segment.safetensors");
/// The file's `format` metadata; a file without it, or with another, is refused.
pub const MODEL_FORMAT: &str = "rivulet-segment-1";
const SEGMENT_MODEL: ModelKind = ModelKind {
    format: MODEL_FORMAT,
    what: "a segmentation model",
};
const SHAPES: Shapes = [(HIDDEN, FEATURES), (HIDDEN, HIDDEN), (1, HIDDEN)];
/// Half-widths of the windows of the local statistics.
const SCALES: [usize; 3] = [1, 3, 7];
/// Half-width of the widest mean of the colour distance.
const CONTEXT: usize = 15;

/// The per-pixel segmentation network (see the module doc).
#[derive(Clone, PartialEq)]
pub struct SegmentNet {
    /// Standardisation of the inputs: x' = (x − mean) / scale.
    pub mean: Vec<f32>,
    pub scale: Vec<f32>,
    /// Row-major (out × in) weights and biases of the three layers.
    pub w: [Vec<f32>; 3],
    pub b: [Vec<f32>; 3],
    /// Training provenance, kept in the file's metadata.
    pub metadata: BTreeMap<String, String>,
}

/// A digest of the weights stands for them, so that recorded parameters stay readable.
impl std::fmt::Debug for SegmentNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let h = crate::mlp::digest(
            self.w
                .iter()
                .chain(&self.b)
                .chain([&self.mean, &self.scale]),
        );
        write!(f, "SegmentNet({h:016x})")
    }
}

/// The features of every pixel of `frame` against the clean plate `plate` (the same size),
/// row-major, [`FEATURES`] per pixel.
pub fn pixel_features(frame: &RgbImage, plate: &RgbImage) -> Vec<f32> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let n = w * h;
    let channel = |img: &RgbImage, c: usize| -> Vec<f32> {
        img.pixels().map(|p| p.0[c] as f32).collect::<Vec<f32>>()
    };
    let f: [Vec<f32>; 3] = std::array::from_fn(|c| channel(frame, c));
    let b: [Vec<f32>; 3] = std::array::from_fn(|c| channel(plate, c));
    let grey = |x: &[Vec<f32>; 3]| -> Vec<f32> {
        (0..n)
            .map(|i| (x[0][i] + x[1][i] + x[2][i]) / 3.0)
            .collect()
    };
    let (gf, gb) = (grey(&f), grey(&b));
    let distance: Vec<f32> = (0..n)
        .map(|i| ((0..3).map(|c| (f[c][i] - b[c][i]).powi(2)).sum::<f32>() / 3.0).sqrt() / 64.0)
        .collect();
    let prod = |a: &[f32], c: &[f32]| a.iter().zip(c).map(|(x, y)| x * y).collect::<Vec<_>>();
    let planes = [
        gf.clone(),
        gb.clone(),
        prod(&gf, &gf),
        prod(&gb, &gb),
        prod(&gf, &gb),
        distance.clone(),
    ];
    let stats: Vec<Vec<Vec<f32>>> = SCALES
        .iter()
        .map(|&k| box_means(&planes, w, h, k))
        .collect();
    let gradient_change: Vec<f32> = {
        let (fx, fy) = sobel(&gf, w, h);
        let (bx, by) = sobel(&gb, w, h);
        (0..n)
            .map(|i| (fx[i] - bx[i]).hypot(fy[i] - by[i]) / 64.0)
            .collect()
    };
    let wide = box_means(std::slice::from_ref(&distance), w, h, CONTEXT);
    let gradient_means = box_means(std::slice::from_ref(&gradient_change), w, h, 3);
    let gradient_wide = box_means(std::slice::from_ref(&gradient_change), w, h, 7);
    let mut out = vec![0.0f32; n * FEATURES];
    out.par_chunks_mut(FEATURES)
        .enumerate()
        .for_each(|(i, row)| {
            let mut k = 0;
            let mut push = |v: f32| {
                row[k] = v;
                k += 1;
            };
            for c in 0..3 {
                push((f[c][i] - b[c][i]) / 64.0);
            }
            push(distance[i]);
            for c in 0..3 {
                push(((f[c][i] + 4.0) / (b[c][i] + 4.0)).ln());
            }
            for m in &stats {
                let var_f = (m[2][i] - m[0][i] * m[0][i]).max(0.0);
                let var_b = (m[3][i] - m[1][i] * m[1][i]).max(0.0);
                let ncc = ((m[4][i] - m[0][i] * m[1][i]) / (var_f * var_b).max(1e-6).sqrt())
                    .clamp(-1.0, 1.0);
                let (sf, sb) = (var_f.sqrt(), var_b.sqrt());
                push(ncc * (sb / 2.0).min(1.0));
                push(sf.ln_1p() - sb.ln_1p());
                push(sb.ln_1p() / 4.0);
                push(m[5][i]);
            }
            push(wide[0][i]);
            push(gradient_change[i]);
            push(gradient_means[0][i]);
            push(gradient_wide[0][i]);
            debug_assert_eq!(k, FEATURES);
        });
    out
}

/// The Sobel derivatives (x, y) of a w × h image, edges replicated.
fn sobel(g: &[f32], w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
    let at = |x: isize, y: isize| {
        g[(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize]
    };
    let mut dx = vec![0.0f32; w * h];
    let mut dy = vec![0.0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let i = y as usize * w + x as usize;
            dx[i] = at(x + 1, y - 1) + 2.0 * at(x + 1, y) + at(x + 1, y + 1)
                - at(x - 1, y - 1)
                - 2.0 * at(x - 1, y)
                - at(x - 1, y + 1);
            dy[i] = at(x - 1, y + 1) + 2.0 * at(x, y + 1) + at(x + 1, y + 1)
                - at(x - 1, y - 1)
                - 2.0 * at(x, y - 1)
                - at(x + 1, y - 1);
        }
    }
    (dx, dy)
}

/// One forward pass over n pixels.
struct Pass {
    /// The standardised inputs.
    x: Vec<f32>,
    a: Activations,
    /// The probability of liquid per pixel.
    p: Vec<f32>,
}

impl SegmentNet {
    /// Glorot-uniform weights, zero biases, inputs taken as they are.
    pub fn new(seed: u64) -> SegmentNet {
        let (w, b) = glorot(&SHAPES, seed);
        SegmentNet {
            mean: vec![0.0; FEATURES],
            scale: vec![1.0; FEATURES],
            w,
            b,
            metadata: BTreeMap::new(),
        }
    }

    fn forward(&self, features: &[f32]) -> Pass {
        let n = features.len() / FEATURES;
        let x: Vec<f32> = features
            .chunks_exact(FEATURES)
            .flat_map(|row| {
                row.iter()
                    .zip(self.mean.iter().zip(&self.scale))
                    .map(|(v, (m, s))| (v - m) / s)
            })
            .collect();
        let a = forward(&x, n, (&self.w, &self.b), &SHAPES, dense_gemm);
        let p = a.out.iter().map(|v| 1.0 / (1.0 + (-v).exp())).collect();
        Pass { x, a, p }
    }

    /// The probability of liquid of each row of `features` ([`FEATURES`] per row).
    pub fn probabilities(&self, features: &[f32]) -> Vec<f32> {
        // Rows in parallel, in chunks large enough to amortise the dispatch.
        features
            .par_chunks(4096 * FEATURES)
            .flat_map_iter(|chunk| self.forward(chunk).p)
            .collect()
    }

    /// The probability map of `frame` against the clean plate, 0–255.
    pub fn probability_map(&self, frame: &RgbImage, plate: &RgbImage) -> GrayImage {
        let p = self.probabilities(&pixel_features(frame, plate));
        let mut out = GrayImage::new(frame.width(), frame.height());
        for (q, p) in out.pixels_mut().zip(p) {
            q.0[0] = (p * 255.0).round().clamp(0.0, 255.0) as u8;
        }
        out
    }

    /// The mean binary cross-entropy of `labels` (0 or 1) under the network, and its
    /// gradient with respect to the weights and biases.
    pub fn loss_and_gradient(&self, features: &[f32], labels: &[f32]) -> LossAndGradient {
        let n = labels.len();
        let pass = self.forward(features);
        let mut loss = 0.0f64;
        let d_o: Vec<f32> = pass
            .p
            .iter()
            .zip(labels)
            .map(|(&p, &y)| {
                let p64 = (p as f64).clamp(1e-7, 1.0 - 1e-7);
                loss -= (y as f64 * p64.ln() + (1.0 - y as f64) * (1.0 - p64).ln()) / n as f64;
                // d/do of the cross-entropy of σ(o).
                (p - y) / n as f32
            })
            .collect();
        let (gw, gb) = backward(&pass.x, &pass.a, &d_o, n, &self.w, &SHAPES, [None, None]);
        LossAndGradient { loss, gw, gb }
    }

    /// Reads a model file; errors name it and say what is wrong (not a safetensors file,
    /// another format or architecture, a missing or misshapen tensor, a non-finite weight).
    pub fn load(path: &Path) -> Result<SegmentNet, VisionError> {
        let bytes = std::fs::read(path).map_err(|e| VisionError::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// [`SegmentNet::load`] on bytes in memory; `path` names them in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<SegmentNet, VisionError> {
        let (mut t, metadata) = read_model(bytes, path, &SEGMENT_MODEL, &tensor_names())?;
        let mut net = SegmentNet::new(0);
        for k in (0..3).rev() {
            net.b[k] = t.pop().expect("one tensor per name");
            net.w[k] = t.pop().expect("one tensor per name");
        }
        net.scale = t.pop().expect("one tensor per name");
        net.mean = t.pop().expect("one tensor per name");
        if net.scale.iter().any(|s| *s <= 0.0) {
            return Err(VisionError::invalid(
                path,
                "tensor `input_scale` has values ≤ 0".to_string(),
            ));
        }
        net.metadata = metadata;
        Ok(net)
    }

    /// The model shipped in the binary.
    pub fn shipped() -> &'static SegmentNet {
        static SHIPPED: std::sync::OnceLock<SegmentNet> = std::sync::OnceLock::new();
        SHIPPED.get_or_init(|| {
            Self::from_bytes(DEFAULT_MODEL, Path::new("builtin:segment"))
                .expect("the shipped segmentation model is valid")
        })
    }

    /// Writes the model (with its metadata) atomically.
    pub fn save(&self, path: &Path) -> Result<(), VisionError> {
        let mut tensors: Vec<(String, &[f32], Vec<usize>)> = vec![
            ("input_mean".into(), &self.mean[..], vec![FEATURES]),
            ("input_scale".into(), &self.scale[..], vec![FEATURES]),
        ];
        for (k, (o, i)) in SHAPES.iter().enumerate() {
            tensors.push((format!("w{k}"), &self.w[k][..], vec![*o, *i]));
            tensors.push((format!("b{k}"), &self.b[k][..], vec![*o]));
        }
        write_model(path, &SEGMENT_MODEL, &self.metadata, &tensors)
    }
}

/// The tensors of a model file, in the order [`SegmentNet::from_bytes`] takes them.
fn tensor_names() -> Vec<(String, usize)> {
    let mut names = vec![
        ("input_mean".to_string(), FEATURES),
        ("input_scale".to_string(), FEATURES),
    ];
    for (k, (o, i)) in SHAPES.iter().enumerate() {
        names.push((format!("w{k}"), o * i));
        names.push((format!("b{k}"), *o));
    }
    names
}

/// What [`SegmentNet::loss_and_gradient`] returns.
pub struct LossAndGradient {
    pub loss: f64,
    pub gw: [Vec<f32>; 3],
    pub gb: [Vec<f32>; 3],
}

/// Training pixels: rows of features and their labels (1 = liquid).
#[derive(Clone, Debug, Default)]
pub struct Samples {
    pub features: Vec<f32>,
    pub labels: Vec<f32>,
}

impl Samples {
    /// Adds `per_class` pixels of the liquid of `truth` (255 = liquid) and as many of the
    /// rest (none of a class the frame lacks), drawn uniformly with replacement by `rng`.
    /// `frame`, `plate` and `truth` must have one size (the callers check it and name the
    /// file).
    pub fn add_frame(
        &mut self,
        frame: &RgbImage,
        plate: &RgbImage,
        truth: &GrayImage,
        per_class: usize,
        rng: &mut ChaCha8Rng,
    ) {
        assert!(
            frame.dimensions() == plate.dimensions() && frame.dimensions() == truth.dimensions(),
            "frame, plate and mask of different sizes"
        );
        let features = pixel_features(frame, plate);
        let (liquid, rest): (Vec<usize>, Vec<usize>) =
            (0..truth.len()).partition(|&i| truth.as_raw()[i] > 127);
        for (class, pixels) in [(1.0, liquid), (0.0, rest)] {
            if pixels.is_empty() {
                continue;
            }
            for _ in 0..per_class {
                let i = pixels[rng.random_range(0..pixels.len())];
                self.features
                    .extend_from_slice(&features[i * FEATURES..(i + 1) * FEATURES]);
                self.labels.push(class);
            }
        }
    }

    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
}

/// How [`train`] runs.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub iterations: usize,
    pub learning_rate: f32,
    /// Pixels per step.
    pub batch: usize,
    pub seed: u64,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            iterations: 8000,
            learning_rate: 3e-3,
            batch: 1024,
            seed: 0,
        }
    }
}

/// One line of the training log.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainLog {
    pub iteration: usize,
    /// The mean loss over the steps since the last line (the cross-entropy here).
    pub loss: f32,
}

/// Trains a fresh network with Adam on `samples`, a random minibatch per step, the inputs
/// standardised by the samples' mean and standard deviation; `tick` is called after every
/// step with the log line when one is due (every 100 steps).
pub fn train(
    samples: &Samples,
    opts: &TrainOptions,
    mut tick: impl FnMut(usize, Option<&TrainLog>),
) -> Result<(SegmentNet, Vec<TrainLog>), VisionError> {
    let n = samples.len();
    let classes = samples.labels.iter().filter(|&&y| y > 0.5).count();
    if classes == 0 || classes == n {
        return Err(VisionError::Invalid {
            path: PathBuf::from("training frames"),
            message: format!(
                "{n} training pixels, {classes} of liquid: both liquid and background are needed"
            ),
        });
    }
    let mut net = SegmentNet::new(opts.seed);
    for j in 0..FEATURES {
        let column = samples.features[j..].iter().step_by(FEATURES);
        let mean = column.clone().map(|v| *v as f64).sum::<f64>() / n as f64;
        let var = column.map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        net.mean[j] = mean as f32;
        net.scale[j] = (var.sqrt() as f32).max(1e-6);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5e9);
    let mut adam = Adam::new(
        opts.learning_rate,
        SHAPES.iter().flat_map(|(o, i)| [o * i, *o]),
    );
    let mut log = LossLog::default();
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for it in 1..=opts.iterations {
        x.clear();
        y.clear();
        for _ in 0..opts.batch.min(n).max(1) {
            let i = rng.random_range(0..n);
            x.extend_from_slice(&samples.features[i * FEATURES..(i + 1) * FEATURES]);
            y.push(samples.labels[i]);
        }
        let g = net.loss_and_gradient(&x, &y);
        if !g.loss.is_finite() {
            return Err(VisionError::Invalid {
                path: PathBuf::from("training"),
                message: format!("the loss became non-finite at iteration {it}"),
            });
        }
        adam.update_layers((&mut net.w, &mut net.b), (&g.gw, &g.gb));
        tick(it, log.add(it, opts.iterations, g.loss));
    }
    Ok((net, log.lines))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use image::{Luma, Rgb};

    /// A textured plate and a frame that shows it through a "lens" (the texture shifted
    /// inside a disc of radius 10 about `centre`), with its true mask.
    pub(crate) fn lens(centre: (f32, f32), shift: f32) -> (RgbImage, RgbImage, GrayImage) {
        let tex = |x: f32, y: f32| (128.0 + 60.0 * (x * 0.7).sin() * (y * 0.5).cos()) as u8;
        let inside =
            |x: u32, y: u32| (x as f32 - centre.0).powi(2) + (y as f32 - centre.1).powi(2) < 100.0;
        let plate = RgbImage::from_fn(64, 40, |x, y| {
            let v = tex(x as f32, y as f32);
            Rgb([v, v, v.saturating_add(10)])
        });
        let frame = RgbImage::from_fn(64, 40, |x, y| {
            if inside(x, y) {
                let v = tex(x as f32 + shift, y as f32 - 0.7 * shift);
                Rgb([v, v, v.saturating_add(10)])
            } else {
                *plate.get_pixel(x, y)
            }
        });
        let mask = GrayImage::from_fn(64, 40, |x, y| Luma([if inside(x, y) { 255 } else { 0 }]));
        (plate, frame, mask)
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        let (plate, frame, mask) = lens((30.0, 20.0), 2.3);
        let mut s = Samples::default();
        s.add_frame(&frame, &plate, &mask, 40, &mut ChaCha8Rng::seed_from_u64(1));
        let mut net = SegmentNet::new(3);
        // A non-trivial standardisation, as training sets.
        net.mean
            .iter_mut()
            .enumerate()
            .for_each(|(j, m)| *m = 0.01 * j as f32);
        net.scale
            .iter_mut()
            .enumerate()
            .for_each(|(j, v)| *v = 0.5 + 0.05 * j as f32);
        let g = net.loss_and_gradient(&s.features, &s.labels);
        let loss = |w: &[Vec<f32>; 3], b: &[Vec<f32>; 3]| {
            let mut n = net.clone();
            (n.w, n.b) = (w.clone(), b.clone());
            n.loss_and_gradient(&s.features, &s.labels).loss
        };
        crate::mlp::gradient_check::assert_matches(
            (&net.w, &net.b),
            (&g.gw, &g.gb),
            loss,
            &[(0, 0), (0, 200), (0, 735), (1, 33), (1, 1000), (2, 7)],
            &[(0, 4), (1, 30), (2, 0)],
            1e-5,
        );
    }

    #[test]
    fn a_frame_equal_to_its_plate_has_no_difference_features() {
        let (plate, _, _) = lens((30.0, 20.0), 0.0);
        let f = pixel_features(&plate, &plate);
        assert_eq!(f.len(), 64 * 40 * FEATURES);
        for row in f.chunks_exact(FEATURES) {
            // Channel differences, distance, log ratios, every mean distance, gradient change.
            // The change of local contrast too (8, 12, 16).
            for j in [0, 1, 2, 3, 4, 5, 6, 8, 10, 12, 14, 16, 18, 19, 20, 21, 22] {
                assert!(row[j].abs() < 1e-5, "feature {j}: {}", row[j]);
            }
        }
    }

    #[test]
    fn sobel_matches_the_kernel_written_out() {
        let (w, h) = (7usize, 5usize);
        let g: Vec<f32> = (0..w * h).map(|i| ((i * 37) % 11) as f32).collect();
        let (dx, dy) = sobel(&g, w, h);
        let (x, y) = (3usize, 2usize);
        let v = |x: usize, y: usize| g[y * w + x];
        let ex = (v(x + 1, y - 1) + 2.0 * v(x + 1, y) + v(x + 1, y + 1))
            - (v(x - 1, y - 1) + 2.0 * v(x - 1, y) + v(x - 1, y + 1));
        let ey = (v(x - 1, y + 1) + 2.0 * v(x, y + 1) + v(x + 1, y + 1))
            - (v(x - 1, y - 1) + 2.0 * v(x, y - 1) + v(x + 1, y - 1));
        assert_eq!((dx[y * w + x], dy[y * w + x]), (ex, ey));
        // A linear ramp in x: 8 × its slope everywhere inside, 0 across.
        let ramp: Vec<f32> = (0..w * h).map(|i| 2.0 * (i % w) as f32).collect();
        let (rx, ry) = sobel(&ramp, w, h);
        assert_eq!(rx[2 * w + 3], 16.0);
        assert_eq!(ry[2 * w + 3], 0.0);
    }

    #[test]
    fn training_learns_to_see_a_refracting_disc_it_was_not_trained_on() {
        let mut s = Samples::default();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for (k, c) in [(18.0, 14.0), (40.0, 24.0), (26.0, 28.0)]
            .iter()
            .enumerate()
        {
            let (plate, frame, mask) = lens(*c, 1.5 + k as f32);
            s.add_frame(&frame, &plate, &mask, 300, &mut rng);
        }
        let (net, log) = train(
            &s,
            &TrainOptions {
                iterations: 400,
                batch: 256,
                ..Default::default()
            },
            |_, _| {},
        )
        .unwrap();
        assert_eq!(log.last().unwrap().iteration, 400);
        assert!(log.last().unwrap().loss < log[0].loss);
        let (plate, frame, mask) = lens((46.0, 16.0), 2.8);
        let p = net.probability_map(&frame, &plate);
        let seen = GrayImage::from_fn(64, 40, |x, y| {
            Luma([if p.get_pixel(x, y).0[0] > 127 { 255 } else { 0 }])
        });
        let iou = crate::metrics::mask_iou(&seen, &mask);
        assert!(iou > 0.6, "IoU {iou:.3}");
        // Nothing is seen where the frame is the plate.
        let empty = net.probability_map(&plate, &plate);
        let fp = empty.pixels().filter(|q| q.0[0] > 127).count();
        assert!(fp < 20, "{fp} pixels of a frame without liquid");
    }

    #[test]
    fn models_round_trip_and_other_files_are_refused_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("seg.safetensors");
        let mut net = SegmentNet::new(5);
        net.mean[3] = 0.25;
        net.metadata.insert("iterations".into(), "7".into());
        net.save(&path).unwrap();
        let mut back = SegmentNet::load(&path).unwrap();
        assert_eq!(
            back.metadata.remove("format").as_deref(),
            Some(MODEL_FORMAT)
        );
        assert_eq!(back, net);
        // A depth model is another format.
        let depth = dir.path().join("depth.safetensors");
        crate::learned::DepthNet::new(1).save(&depth).unwrap();
        let e = SegmentNet::load(&depth).unwrap_err().to_string();
        assert!(
            e.contains("depth.safetensors") && e.contains("not a segmentation model"),
            "{e}"
        );
        let junk = dir.path().join("junk.safetensors");
        std::fs::write(&junk, b"not a model").unwrap();
        let e = SegmentNet::load(&junk).unwrap_err().to_string();
        assert!(
            e.contains("junk.safetensors") && e.contains("not a safetensors"),
            "{e}"
        );
        assert_eq!(SegmentNet::shipped().w[0].len(), HIDDEN * FEATURES);
    }
}

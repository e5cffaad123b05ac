//! The convolutional segmenter: a small U-Net from a frame and its clean plate to the
//! probability that each pixel shows liquid.
//!
//! The per-pixel network of [`crate::segment_net`] sees hand-made statistics of fixed
//! windows, so its masks come out blocky and it cannot learn the shapes that clear water
//! makes: an outline of refracted background around a body that looks like the floor
//! behind it. A convolutional network learns its own filters and, through three halvings of
//! the resolution, sees 8× coarser context, so it can fill a body from its edges.
//!
//! **Inputs** ([`INPUTS`] channels per pixel, from 8-bit colour): the frame and the plate,
//! each scaled to −½…½, and four times their difference. **Network**: two 3×3 convolutions
//! with ReLU per level at full, ½, ¼ and ⅛ resolution ([`WIDTH`], 2·[`WIDTH`] channels),
//! 2×2 average pooling down, nearest-neighbour upsampling back, each level's encoder output
//! concatenated to the decoder input (skip connections), and a 1×1 convolution to one logit.
//! Frames are padded to a multiple of 8 by repeating their edges. **Training** ([`train`]):
//! random crops of the training frames, flipped, with their colour channels permuted and a
//! common gain on frame and plate (so that tints and exposure seen in training do not
//! become the cue); the loss is the pixels' mean binary cross-entropy plus the soft Dice
//! loss of the batch (the Dice term weighs a thin sheet or a spray of droplets as much as a
//! large body; taken per batch, not per crop, so that a crop without liquid is not pushed
//! to see nothing at all); Adam with a cosine-decayed learning rate; every gradient is
//! exact (hand-written, checked against finite differences in the tests). A [`Checkpoint`]
//! lets a killed training resume bit for bit.
//!
//! Written by hand over faer's GEMM (im2col convolutions) because the network is 15
//! convolutions evaluated on the CPU: a tensor framework would add a large dependency to
//! the binary for that, and none of the maintained pure-Rust ones is needed elsewhere.

use std::collections::BTreeMap;
use std::path::Path;

use faer::{Accum, MatMut, MatRef, Par};
use image::{GrayImage, RgbImage};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::mlp::{read_model, write_model, Adam, LossLog, ModelKind};
use crate::VisionError;

/// Input channels per pixel.
pub const INPUTS: usize = 9;
/// Channels at full resolution; the coarser levels have twice as many.
pub const WIDTH: usize = 16;
/// Frames are padded to a multiple of this (three halvings).
pub const MULTIPLE: usize = 8;
/// The model shipped in the binary (`models/segment_unet.safetensors`).
pub static DEFAULT_MODEL: &[u8] = include_bytes!("../../../models/segment_unet.safetensors");
/// The file's `format` metadata; a file without it, or with another, is refused.
pub const MODEL_FORMAT: &str = "rivulet-segment-unet-1";
const UNET_MODEL: ModelKind = ModelKind {
    format: MODEL_FORMAT,
    what: "a convolutional segmentation model",
};

const W1: usize = WIDTH;
const W2: usize = 2 * WIDTH;
/// The convolutions in the order of the forward pass: name, input channels, output
/// channels, kernel size. Every one but the last is followed by a ReLU.
pub const LAYERS: [(&str, usize, usize, usize); 15] = [
    ("enc1a", INPUTS, W1, 3),
    ("enc1b", W1, W1, 3),
    ("enc2a", W1, W2, 3),
    ("enc2b", W2, W2, 3),
    ("enc3a", W2, W2, 3),
    ("enc3b", W2, W2, 3),
    ("bottom_a", W2, W2, 3),
    ("bottom_b", W2, W2, 3),
    ("dec3a", 2 * W2, W2, 3),
    ("dec3b", W2, W2, 3),
    ("dec2a", 2 * W2, W2, 3),
    ("dec2b", W2, W1, 3),
    ("dec1a", 2 * W1, W1, 3),
    ("dec1b", W1, W1, 3),
    ("logit", W1, 1, 1),
];

/// One convolution's weights: `w` is (out × in × k × k) row-major, as PyTorch's OIHW.
#[derive(Clone, Debug, PartialEq)]
pub struct ConvWeights {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

/// The convolutional segmentation network (see the module doc).
#[derive(Clone, PartialEq)]
pub struct SegmentUNet {
    /// One entry per [`LAYERS`] entry.
    pub layers: Vec<ConvWeights>,
    /// Training provenance, kept in the file's metadata.
    pub metadata: BTreeMap<String, String>,
}

/// A digest of the weights stands for them, so that recorded parameters stay readable.
impl std::fmt::Debug for SegmentUNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let h = crate::mlp::digest(self.layers.iter().flat_map(|l| [&l.w, &l.b]));
        write!(f, "SegmentUNet({h:016x})")
    }
}

/// The shape of a convolution: input and output channels and the (odd) kernel size.
#[derive(Clone, Copy, Debug)]
struct Shape {
    cin: usize,
    cout: usize,
    k: usize,
}

fn shape(layer: usize) -> Shape {
    let (_, cin, cout, k) = LAYERS[layer];
    Shape { cin, cout, k }
}

/// Rows of the output per im2col band: the band's columns stay near 4 MB.
fn band_rows(s: Shape, w: usize) -> usize {
    ((1usize << 20) / (s.cin * s.k * s.k * w).max(1)).max(1)
}

/// The runs of pixels that im2col copies for output rows `r0..r1` of a convolution with
/// zero padding k/2 over cin planes of h × w: `f(col, image, len)` for each run of `len`
/// values, starting at `col` in the im2col matrix ((cin·k·k) × (rows·w), row-major) and at
/// `image` in the planes. Entries of no run are the zero padding.
fn im2col_runs(
    s: Shape,
    (h, w): (usize, usize),
    (r0, r1): (usize, usize),
    mut f: impl FnMut(usize, usize, usize),
) {
    let pad = (s.k / 2) as isize;
    let bp = (r1 - r0) * w;
    for ci in 0..s.cin {
        for ky in 0..s.k {
            for kx in 0..s.k {
                let row = ((ci * s.k + ky) * s.k + kx) * bp;
                let dx = kx as isize - pad;
                // The output columns whose source column x + dx is inside the image.
                let lo = (-dx).max(0) as usize;
                let hi = (w as isize - dx).min(w as isize).max(0) as usize;
                for y in r0..r1 {
                    let sy = y as isize + ky as isize - pad;
                    if sy < 0 || sy >= h as isize || lo >= hi {
                        continue;
                    }
                    let image = ci * h * w + sy as usize * w + (lo as isize + dx) as usize;
                    f(row + (y - r0) * w + lo, image, hi - lo);
                }
            }
        }
    }
}

/// The im2col matrix ((cin·k·k) × (rows·w), row-major) of output rows `r0..r1` of a
/// convolution with zero padding k/2 over `x` (cin × h × w).
fn im2col(x: &[f32], s: Shape, size: (usize, usize), (r0, r1): (usize, usize)) -> Vec<f32> {
    let mut col = vec![0.0f32; s.cin * s.k * s.k * (r1 - r0) * size.1];
    im2col_runs(s, size, (r0, r1), |c, i, n| {
        col[c..c + n].copy_from_slice(&x[i..i + n])
    });
    col
}

/// Adds the im2col-shaped gradient `dcol` of output rows `r0..r1` back onto `dx`
/// (cin × h × w): the adjoint of [`im2col`].
fn col2im_add(dcol: &[f32], dx: &mut [f32], s: Shape, size: (usize, usize), rows: (usize, usize)) {
    im2col_runs(s, size, rows, |c, i, n| {
        for (d, v) in dx[i..i + n].iter_mut().zip(&dcol[c..c + n]) {
            *d += v;
        }
    });
}

fn view(a: &[f32], rows: usize, cols: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice(&a[..rows * cols], rows, cols)
}

fn view_mut(a: &mut [f32], rows: usize, cols: usize) -> MatMut<'_, f32> {
    MatMut::from_row_major_slice_mut(&mut a[..rows * cols], rows, cols)
}

/// The output bands of a convolution over an h-row image.
fn bands(s: Shape, (h, w): (usize, usize)) -> Vec<(usize, usize)> {
    let rows = band_rows(s, w);
    (0..h.div_ceil(rows))
        .map(|b| (b * rows, ((b + 1) * rows).min(h)))
        .collect()
}

/// y = conv(x) + b (cout × h × w), then a ReLU if `relu`. The bands run in parallel, each
/// its own GEMM, so the result does not depend on the thread count.
fn conv_forward(
    l: &ConvWeights,
    s: Shape,
    x: &[f32],
    (h, w): (usize, usize),
    relu: bool,
) -> Vec<f32> {
    let kk = s.cin * s.k * s.k;
    let parts: Vec<((usize, usize), Vec<f32>)> = bands(s, (h, w))
        .into_par_iter()
        .map(|(r0, r1)| {
            let bp = (r1 - r0) * w;
            let col = im2col(x, s, (h, w), (r0, r1));
            let mut out = vec![0.0f32; s.cout * bp];
            faer::linalg::matmul::matmul(
                view_mut(&mut out, s.cout, bp),
                Accum::Replace,
                view(&l.w, s.cout, kk),
                view(&col, kk, bp),
                1.0f32,
                Par::Seq,
            );
            for (row, b) in out.chunks_exact_mut(bp).zip(&l.b) {
                for v in row.iter_mut() {
                    *v += b;
                    if relu && *v < 0.0 {
                        *v = 0.0;
                    }
                }
            }
            ((r0, r1), out)
        })
        .collect();
    let n = h * w;
    let mut y = vec![0.0f32; s.cout * n];
    for ((r0, r1), out) in parts {
        let bp = (r1 - r0) * w;
        for co in 0..s.cout {
            y[co * n + r0 * w..co * n + r1 * w].copy_from_slice(&out[co * bp..(co + 1) * bp]);
        }
    }
    y
}

/// Backpropagates dL/dy through [`conv_forward`]: adds the weight and bias gradients to
/// `g`, and returns dL/dx unless `need_dx` is false. `y` is the forward output (for the
/// ReLU's mask).
#[allow(clippy::too_many_arguments)]
fn conv_backward(
    l: &ConvWeights,
    s: Shape,
    x: &[f32],
    y: &[f32],
    dy: &[f32],
    (h, w): (usize, usize),
    relu: bool,
    g: &mut ConvWeights,
    need_dx: bool,
) -> Vec<f32> {
    let kk = s.cin * s.k * s.k;
    let n = h * w;
    let mut dx = if need_dx {
        vec![0.0f32; s.cin * n]
    } else {
        Vec::new()
    };
    for (r0, r1) in bands(s, (h, w)) {
        let bp = (r1 - r0) * w;
        // dL/d(pre-activation) of the band, cout × bp.
        let mut dz = vec![0.0f32; s.cout * bp];
        for co in 0..s.cout {
            let src = co * n + r0 * w..co * n + r1 * w;
            let dst = &mut dz[co * bp..(co + 1) * bp];
            if relu {
                for ((d, &gy), &yv) in dst.iter_mut().zip(&dy[src.clone()]).zip(&y[src]) {
                    *d = if yv > 0.0 { gy } else { 0.0 };
                }
            } else {
                dst.copy_from_slice(&dy[src]);
            }
            g.b[co] += dst.iter().sum::<f32>();
        }
        let col = im2col(x, s, (h, w), (r0, r1));
        // dW += dz · colᵀ.
        faer::linalg::matmul::matmul(
            view_mut(&mut g.w, s.cout, kk),
            Accum::Add,
            view(&dz, s.cout, bp),
            view(&col, kk, bp).transpose(),
            1.0f32,
            Par::Seq,
        );
        if need_dx {
            // dcol = Wᵀ · dz, then back onto the image.
            let mut dcol = col;
            faer::linalg::matmul::matmul(
                view_mut(&mut dcol, kk, bp),
                Accum::Replace,
                view(&l.w, s.cout, kk).transpose(),
                view(&dz, s.cout, bp),
                1.0f32,
                Par::Seq,
            );
            col2im_add(&dcol, &mut dx, s, (h, w), (r0, r1));
        }
    }
    dx
}

/// 2×2 average pooling of c planes of h × w (both even).
fn pool(x: &[f32], c: usize, (h, w): (usize, usize)) -> Vec<f32> {
    let (h2, w2) = (h / 2, w / 2);
    let mut y = vec![0.0f32; c * h2 * w2];
    for ci in 0..c {
        let p = &x[ci * h * w..];
        for yy in 0..h2 {
            for xx in 0..w2 {
                let i = 2 * yy * w + 2 * xx;
                y[(ci * h2 + yy) * w2 + xx] = 0.25 * (p[i] + p[i + 1] + p[i + w] + p[i + w + 1]);
            }
        }
    }
    y
}

/// The adjoint of [`pool`]: each input pixel gets a quarter of its output's gradient.
fn pool_backward_add(dy: &[f32], dx: &mut [f32], c: usize, (h, w): (usize, usize)) {
    let (h2, w2) = (h / 2, w / 2);
    for ci in 0..c {
        for yy in 0..h2 {
            for xx in 0..w2 {
                let g = 0.25 * dy[(ci * h2 + yy) * w2 + xx];
                let i = ci * h * w + 2 * yy * w + 2 * xx;
                dx[i] += g;
                dx[i + 1] += g;
                dx[i + w] += g;
                dx[i + w + 1] += g;
            }
        }
    }
}

/// Nearest-neighbour 2× upsampling of c planes of h × w.
fn upsample(x: &[f32], c: usize, (h, w): (usize, usize)) -> Vec<f32> {
    let (h2, w2) = (2 * h, 2 * w);
    let mut y = vec![0.0f32; c * h2 * w2];
    for ci in 0..c {
        for yy in 0..h2 {
            for xx in 0..w2 {
                y[(ci * h2 + yy) * w2 + xx] = x[(ci * h + yy / 2) * w + xx / 2];
            }
        }
    }
    y
}

/// The adjoint of [`upsample`] (h × w the small size): the sum of the four gradients.
fn upsample_backward(dy: &[f32], c: usize, (h, w): (usize, usize)) -> Vec<f32> {
    let (h2, w2) = (2 * h, 2 * w);
    let mut dx = vec![0.0f32; c * h * w];
    for ci in 0..c {
        for yy in 0..h2 {
            for xx in 0..w2 {
                dx[(ci * h + yy / 2) * w + xx / 2] += dy[(ci * h2 + yy) * w2 + xx];
            }
        }
    }
    dx
}

/// The inputs of one forward pass and every intermediate a backward pass needs.
struct Tape {
    /// (h, w) at full resolution.
    size: (usize, usize),
    /// The input of each convolution, where it is not the output of the one before
    /// (`None`): the network input, the pooled maps and the concatenations.
    inputs: Vec<Option<Vec<f32>>>,
    /// The output of each convolution (after its ReLU); the last is the logits. Without a
    /// tape (inference) only the logits are kept.
    outputs: Vec<Vec<f32>>,
}

impl Tape {
    fn input(&self, i: usize) -> &[f32] {
        match &self.inputs[i] {
            Some(x) => x,
            None => &self.outputs[i - 1],
        }
    }
}

/// The sizes of the four levels of an h × w input.
fn level_sizes((h, w): (usize, usize)) -> [(usize, usize); 4] {
    [(h, w), (h / 2, w / 2), (h / 4, w / 4), (h / 8, w / 8)]
}

fn concat(mut a: Vec<f32>, b: &[f32]) -> Vec<f32> {
    a.extend_from_slice(b);
    a
}

impl SegmentUNet {
    /// He-uniform weights (for ReLU) and zero biases, from `seed`.
    pub fn new(seed: u64) -> SegmentUNet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let layers = LAYERS
            .iter()
            .map(|&(_, cin, cout, k)| {
                let a = (6.0 / (cin * k * k) as f32).sqrt();
                ConvWeights {
                    w: (0..cout * cin * k * k)
                        .map(|_| rng.random_range(-a..a))
                        .collect(),
                    b: vec![0.0; cout],
                }
            })
            .collect();
        SegmentUNet {
            layers,
            metadata: BTreeMap::new(),
        }
    }

    fn zeros_like() -> Vec<ConvWeights> {
        LAYERS
            .iter()
            .map(|&(_, cin, cout, k)| ConvWeights {
                w: vec![0.0; cout * cin * k * k],
                b: vec![0.0; cout],
            })
            .collect()
    }

    /// The forward pass over `x` ([`INPUTS`] × h × w, both multiples of [`MULTIPLE`]),
    /// keeping what the backward pass needs if `keep`.
    fn forward(&self, x: Vec<f32>, size: (usize, usize), keep: bool) -> Tape {
        let sizes = level_sizes(size);
        let mut tape = Tape {
            size,
            inputs: Vec::new(),
            outputs: Vec::new(),
        };
        // Convolution `i` of `input` (or of the last output) at `level`; its output becomes
        // the tape's last.
        let conv = |tape: &mut Tape, input: Option<Vec<f32>>, level: usize| {
            let i = tape.inputs.len();
            let x = match &input {
                Some(x) => &x[..],
                None => &tape.outputs[tape.outputs.len() - 1][..],
            };
            let y = conv_forward(
                &self.layers[i],
                shape(i),
                x,
                sizes[level],
                i + 1 < LAYERS.len(),
            );
            if !keep {
                tape.outputs.clear();
            }
            tape.inputs.push(if keep { input } else { None });
            tape.outputs.push(y);
        };
        // Encoder: two convolutions per level, then a pooling; the decoder needs each
        // level's output again (the skips).
        let mut skips = Vec::new();
        let mut pooled = Some(x);
        for (level, &level_size) in sizes.iter().enumerate() {
            conv(&mut tape, pooled.take(), level);
            conv(&mut tape, None, level);
            if level < 3 {
                let e = Self::last_output(&tape).to_vec();
                pooled = Some(pool(&e, shape(2 * level + 1).cout, level_size));
                skips.push(e);
            }
        }
        // Decoder: upsample the level below, concatenate the skip, two convolutions.
        for level in (0..3).rev() {
            let c = shape(tape.inputs.len() - 1).cout;
            let up = upsample(Self::last_output(&tape), c, sizes[level + 1]);
            conv(&mut tape, Some(concat(up, &skips[level])), level);
            conv(&mut tape, None, level);
        }
        conv(&mut tape, None, 0);
        tape
    }

    /// The last output of a forward pass: the logits once it is complete.
    fn last_output(tape: &Tape) -> &[f32] {
        tape.outputs.last().expect("a logit layer")
    }

    /// The gradients of the weights given dL/d(logits) `dz` (h × w).
    fn backward(&self, tape: &Tape, dz: &[f32]) -> Vec<ConvWeights> {
        let sizes = level_sizes(tape.size);
        let mut g = Self::zeros_like();
        let back = |i: usize, dy: &[f32], level: usize, g: &mut Vec<ConvWeights>, need: bool| {
            conv_backward(
                &self.layers[i],
                shape(i),
                tape.input(i),
                &tape.outputs[i],
                dy,
                sizes[level],
                i + 1 < LAYERS.len(),
                &mut g[i],
                need,
            )
        };
        let mut d = back(14, dz, 0, &mut g, true);
        // The decoder, from full resolution up; the skips' gradients wait for the encoder.
        let mut d_skip: Vec<Vec<f32>> = vec![Vec::new(); 3];
        for (level, (a, b)) in [(0usize, (12usize, 13usize)), (1, (10, 11)), (2, (8, 9))] {
            let d_mid = back(b, &d, level, &mut g, true);
            let d_cat = back(a, &d_mid, level, &mut g, true);
            let n = sizes[level].0 * sizes[level].1;
            let c_up = shape(a).cin - shape(a).cin / 2;
            let (d_up, d_s) = d_cat.split_at(c_up * n);
            d_skip[level] = d_s.to_vec();
            d = upsample_backward(d_up, c_up, sizes[level + 1]);
        }
        // The encoder, from the bottom down.
        for level in (0..4).rev() {
            let (a, b) = (2 * level, 2 * level + 1);
            let d_mid = back(b, &d, level, &mut g, true);
            let d_in = back(a, &d_mid, level, &mut g, level > 0);
            if level > 0 {
                let c = shape(a).cin;
                let mut d_e = std::mem::take(&mut d_skip[level - 1]);
                pool_backward_add(&d_in, &mut d_e, c, sizes[level - 1]);
                d = d_e;
            }
        }
        g
    }

    /// The logits of every pixel of `frame` against the clean plate (the same size),
    /// row-major.
    pub fn logits(&self, frame: &RgbImage, plate: &RgbImage) -> Vec<f32> {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        if w == 0 || h == 0 {
            return Vec::new();
        }
        let (hp, wp) = (
            h.div_ceil(MULTIPLE) * MULTIPLE,
            w.div_ceil(MULTIPLE) * MULTIPLE,
        );
        let x = inputs(frame, plate, Crop::whole(h, w, hp, wp));
        let tape = self.forward(x, (hp, wp), false);
        let z = Self::last_output(&tape);
        (0..h)
            .flat_map(|y| z[y * wp..y * wp + w].iter().copied())
            .collect()
    }

    /// The probability map of `frame` against the clean plate, 0–255.
    pub fn probability_map(&self, frame: &RgbImage, plate: &RgbImage) -> GrayImage {
        let z = self.logits(frame, plate);
        let mut out = GrayImage::new(frame.width(), frame.height());
        for (q, z) in out.pixels_mut().zip(z) {
            q.0[0] = (255.0 / (1.0 + (-z).exp())).round().clamp(0.0, 255.0) as u8;
        }
        out
    }

    /// The loss of a batch of training crops (each [`INPUTS`] × h × w with its size and its
    /// 0/1 labels): the mean binary cross-entropy over all their pixels plus the soft Dice
    /// loss of the batch, and the weights' gradient. The crops run in parallel and their
    /// gradients are summed in order, so the result does not depend on the thread count.
    fn batch_loss_and_gradient(
        &self,
        crops: Vec<(Vec<f32>, (usize, usize))>,
        labels: &[Vec<f32>],
    ) -> (f64, Vec<ConvWeights>) {
        let tapes: Vec<Tape> = crops
            .into_par_iter()
            .map(|(x, size)| self.forward(x, size, true))
            .collect();
        let z: Vec<f32> = tapes
            .iter()
            .flat_map(|t| Self::last_output(t).iter().copied())
            .collect();
        let y: Vec<f32> = labels.iter().flatten().copied().collect();
        let (loss, dz) = bce_dice(&z, &y);
        let mut offsets = vec![0usize];
        for t in &tapes {
            offsets.push(offsets.last().expect("starts at 0") + t.size.0 * t.size.1);
        }
        let grads: Vec<Vec<ConvWeights>> = tapes
            .par_iter()
            .enumerate()
            .map(|(k, t)| self.backward(t, &dz[offsets[k]..offsets[k + 1]]))
            .collect();
        let mut total = Self::zeros_like();
        for g in &grads {
            for (acc, g) in total.iter_mut().zip(g) {
                acc.w.iter_mut().zip(&g.w).for_each(|(a, v)| *a += v);
                acc.b.iter_mut().zip(&g.b).for_each(|(a, v)| *a += v);
            }
        }
        (loss, total)
    }

    /// Reads a model file; errors name it and say what is wrong (not a safetensors file,
    /// another format or architecture, a missing or misshapen tensor, a non-finite weight).
    pub fn load(path: &Path) -> Result<SegmentUNet, VisionError> {
        let bytes = std::fs::read(path).map_err(|e| VisionError::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// [`SegmentUNet::load`] on bytes in memory; `path` names them in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<SegmentUNet, VisionError> {
        let names: Vec<(String, usize)> = layer_tensors("")
            .map(|(name, shape)| (name, shape.iter().product()))
            .collect();
        let (t, metadata) = read_model(bytes, path, &UNET_MODEL, &names)?;
        let layers = layers_from(&mut t.into_iter());
        Ok(SegmentUNet { layers, metadata })
    }

    /// The model shipped in the binary.
    pub fn shipped() -> &'static SegmentUNet {
        static SHIPPED: std::sync::OnceLock<SegmentUNet> = std::sync::OnceLock::new();
        SHIPPED.get_or_init(|| {
            Self::from_bytes(DEFAULT_MODEL, Path::new("builtin:segment_unet"))
                .expect("the shipped segmentation model is valid")
        })
    }

    /// Writes the model (with its metadata) atomically.
    pub fn save(&self, path: &Path) -> Result<(), VisionError> {
        let tensors: Vec<(String, &[f32], Vec<usize>)> = layer_tensors("")
            .zip(self.layers.iter().flat_map(|l| [&l.w[..], &l.b[..]]))
            .map(|((name, shape), values)| (name, values, shape))
            .collect();
        write_model(path, &UNET_MODEL, &self.metadata, &tensors)
    }
}

/// The mean binary cross-entropy of σ(z) against `y` plus the soft Dice loss
/// 1 − (2Σpy + 1)/(Σp + Σy + 1), and its gradient with respect to z.
fn bce_dice(z: &[f32], y: &[f32]) -> (f64, Vec<f32>) {
    let n = z.len() as f64;
    let p: Vec<f64> = z
        .iter()
        .map(|&v| 1.0 / (1.0 + (-(v as f64)).exp()))
        .collect();
    let mut bce = 0.0f64;
    for (&zi, &yi) in z.iter().zip(y) {
        // log(1 + e^z) − y·z, stable for both signs.
        let zi = zi as f64;
        bce += zi.max(0.0) - zi * yi as f64 + (-zi.abs()).exp().ln_1p();
    }
    let inter: f64 = p.iter().zip(y).map(|(p, &y)| p * y as f64).sum();
    let total: f64 = p.iter().sum::<f64>() + y.iter().map(|&v| v as f64).sum::<f64>();
    let (num, den) = (2.0 * inter + 1.0, total + 1.0);
    let loss = bce / n + 1.0 - num / den;
    let dz = p
        .iter()
        .zip(y)
        .map(|(&p, &yi)| {
            let d_bce = (p - yi as f64) / n;
            let d_dice_dp = -(2.0 * yi as f64 * den - num) / (den * den);
            (d_bce + d_dice_dp * p * (1.0 - p)) as f32
        })
        .collect();
    (loss, dz)
}

/// Where a network input comes from: `rows × cols` pixels starting at (`top`, `left`) of
/// the source, rows and columns past its edge repeating the edge, optionally mirrored left
/// to right, with the colour channels permuted and a gain.
#[derive(Clone, Copy, Debug)]
struct Crop {
    top: usize,
    left: usize,
    rows: usize,
    cols: usize,
    /// The source's size (h, w).
    source: (usize, usize),
    flip: bool,
    channels: [usize; 3],
    gain: f32,
}

impl Crop {
    /// The whole image, padded to `hp × wp`.
    fn whole(h: usize, w: usize, hp: usize, wp: usize) -> Crop {
        Crop {
            top: 0,
            left: 0,
            rows: hp,
            cols: wp,
            source: (h, w),
            flip: false,
            channels: [0, 1, 2],
            gain: 1.0,
        }
    }

    /// The source pixel of input pixel (y, x).
    fn source_pixel(&self, y: usize, x: usize) -> (u32, u32) {
        let x = if self.flip { self.cols - 1 - x } else { x };
        (
            (self.left + x).min(self.source.1 - 1) as u32,
            (self.top + y).min(self.source.0 - 1) as u32,
        )
    }
}

/// The network input ([`INPUTS`] × rows × cols) of `frame` against `plate` over `crop`.
fn inputs(frame: &RgbImage, plate: &RgbImage, crop: Crop) -> Vec<f32> {
    let n = crop.rows * crop.cols;
    let mut x = vec![0.0f32; INPUTS * n];
    for y in 0..crop.rows {
        for xx in 0..crop.cols {
            let (sx, sy) = crop.source_pixel(y, xx);
            let (f, p) = (frame.get_pixel(sx, sy).0, plate.get_pixel(sx, sy).0);
            let i = y * crop.cols + xx;
            for (c, &src) in crop.channels.iter().enumerate() {
                let fv = (f[src] as f32 / 255.0 * crop.gain).min(1.0);
                let pv = (p[src] as f32 / 255.0 * crop.gain).min(1.0);
                x[c * n + i] = fv - 0.5;
                x[(3 + c) * n + i] = pv - 0.5;
                x[(6 + c) * n + i] = 4.0 * (fv - pv);
            }
        }
    }
    x
}

/// One training frame: the frame, its clean plate and its true mask (255 = liquid), all
/// one size.
#[derive(Clone, Debug)]
pub struct TrainFrame {
    pub frame: RgbImage,
    pub plate: std::sync::Arc<RgbImage>,
    pub mask: GrayImage,
}

/// How [`train`] runs.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainOptions {
    pub iterations: usize,
    /// The starting learning rate; it decays by a cosine to 5 % of itself.
    pub learning_rate: f32,
    /// Crops per step.
    pub batch: usize,
    /// The side of the square crops, a multiple of [`MULTIPLE`] (smaller frames give
    /// smaller crops).
    pub crop: usize,
    pub seed: u64,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            iterations: 4000,
            learning_rate: 2e-3,
            batch: 8,
            crop: 128,
            seed: 0,
        }
    }
}

/// One line of the training log (the loss is the cross-entropy plus the Dice loss).
pub use crate::segment_net::TrainLog;

/// The crops of step `it`: each draws its frame, place, flip, channel order and gain from a
/// generator seeded by (seed, step, crop), so that a run's steps do not depend on each other
/// or on the thread count.
fn draw_crop(frames: &[TrainFrame], side: usize, seed: u64, it: usize, k: usize) -> (usize, Crop) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e6_u64.wrapping_mul(it as u64 + 1));
    rng.set_stream(k as u64);
    let f = rng.random_range(0..frames.len());
    let (w, h) = frames[f].frame.dimensions();
    let (w, h) = (w as usize, h as usize);
    let rows = side.min(h / MULTIPLE * MULTIPLE);
    let cols = side.min(w / MULTIPLE * MULTIPLE);
    let mut channels = [0usize, 1, 2];
    for i in (1..3).rev() {
        channels.swap(i, rng.random_range(0..=i));
    }
    let crop = Crop {
        top: rng.random_range(0..=h - rows),
        left: rng.random_range(0..=w - cols),
        rows,
        cols,
        source: (h, w),
        flip: rng.random_bool(0.5),
        channels,
        gain: rng.random_range(0.7..1.3),
    };
    (f, crop)
}

/// The labels (0/1) of `mask` over `crop`.
fn labels(mask: &GrayImage, crop: &Crop) -> Vec<f32> {
    let mut y = Vec::with_capacity(crop.rows * crop.cols);
    for r in 0..crop.rows {
        for c in 0..crop.cols {
            let (sx, sy) = crop.source_pixel(r, c);
            y.push(if mask.get_pixel(sx, sy).0[0] > 127 {
                1.0
            } else {
                0.0
            });
        }
    }
    y
}

/// Where a training is kept between runs: a checkpoint file, written atomically every 100
/// steps and after the last, from which a run killed midway resumes bit for bit (each
/// step's crops are drawn from the seed and the step alone). `metadata` is what the
/// checkpoint must match to be resumed, beside the options (e.g. the data's hash).
#[derive(Clone, Debug)]
pub struct Checkpoint {
    pub path: std::path::PathBuf,
    /// Continue from the file; without it an existing file is an error unless `replace`.
    pub resume: bool,
    pub replace: bool,
    pub metadata: BTreeMap<String, String>,
}

impl Checkpoint {
    /// The checkpoint of a model written to `model` (`model` with `.checkpoint` appended),
    /// with no metadata to match beyond the options.
    pub fn beside(model: &Path, resume: bool, replace: bool) -> Checkpoint {
        let mut path = model.as_os_str().to_owned();
        path.push(".checkpoint");
        Checkpoint {
            path: path.into(),
            resume,
            replace,
            metadata: BTreeMap::new(),
        }
    }
}

/// The checkpoint file's `format` metadata.
pub const CHECKPOINT_FORMAT: &str = "rivulet-segment-unet-checkpoint-1";
const CHECKPOINT: ModelKind = ModelKind {
    format: CHECKPOINT_FORMAT,
    what: "a convolutional segmenter's training checkpoint",
};

/// What a checkpoint records of the options: a resumed run must have the same.
fn option_metadata(opts: &TrainOptions) -> BTreeMap<String, String> {
    [
        ("iterations", opts.iterations.to_string()),
        ("learning_rate", opts.learning_rate.to_string()),
        ("batch", opts.batch.to_string()),
        ("crop", opts.crop.to_string()),
        ("seed", opts.seed.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The tensors of a checkpoint: each layer's weights and biases, then Adam's moments of
/// each, in the order of [`LAYERS`].
fn checkpoint_names() -> Vec<(String, usize)> {
    ["", "adam_m.", "adam_v."]
        .into_iter()
        .flat_map(layer_tensors)
        .map(|(name, shape)| (name, shape.iter().product()))
        .collect()
}

/// Each layer's weight and bias tensor, in the order of [`LAYERS`]: name (after `prefix`)
/// and shape (weights OIHW, as PyTorch).
fn layer_tensors(prefix: &str) -> impl Iterator<Item = (String, Vec<usize>)> + '_ {
    LAYERS.iter().flat_map(move |&(name, cin, cout, k)| {
        [
            (format!("{prefix}{name}.weight"), vec![cout, cin, k, k]),
            (format!("{prefix}{name}.bias"), vec![cout]),
        ]
    })
}

/// The layers from their tensors in the order of [`layer_tensors`] (already checked by
/// name and length).
fn layers_from(t: &mut impl Iterator<Item = Vec<f32>>) -> Vec<ConvWeights> {
    LAYERS
        .iter()
        .map(|_| ConvWeights {
            w: t.next().expect("one tensor per name"),
            b: t.next().expect("one tensor per name"),
        })
        .collect()
}

/// Network, optimiser and log after `iteration` steps.
struct TrainState {
    net: SegmentUNet,
    adam: Adam,
    iteration: usize,
    log: Vec<TrainLog>,
    /// Wall time and runs of the training so far (the earlier runs' for a resumed one).
    wall_s: f64,
    runs: usize,
}

impl TrainState {
    fn save(&self, c: &Checkpoint, opts: &TrainOptions) -> Result<(), VisionError> {
        let (step, m, v) = self.adam.moments();
        let mut tensors: Vec<(String, &[f32], Vec<usize>)> = Vec::new();
        let names = checkpoint_names();
        let values = self
            .net
            .layers
            .iter()
            .flat_map(|l| [&l.w, &l.b])
            .chain(m)
            .chain(v);
        for ((name, len), values) in names.into_iter().zip(values) {
            tensors.push((name, &values[..], vec![len]));
        }
        let mut meta = c.metadata.clone();
        meta.extend(option_metadata(opts));
        meta.insert("iteration".into(), self.iteration.to_string());
        meta.insert("adam_step".into(), step.to_string());
        meta.insert("train_wall_s".into(), format!("{:.1}", self.wall_s));
        meta.insert("train_runs".into(), self.runs.to_string());
        meta.insert(
            "log".into(),
            serde_json::to_string(&self.log).expect("a log serialises"),
        );
        write_model(&c.path, &CHECKPOINT, &meta, &tensors)
    }

    /// Reads `c`'s file, refusing one whose options or metadata differ from this run's.
    fn load(c: &Checkpoint, opts: &TrainOptions) -> Result<TrainState, VisionError> {
        let bytes = std::fs::read(&c.path).map_err(|e| VisionError::io(&c.path, e))?;
        let (t, meta) = read_model(&bytes, &c.path, &CHECKPOINT, &checkpoint_names())?;
        let bad = |m: String| VisionError::invalid(&c.path, m);
        let mut expected = c.metadata.clone();
        expected.extend(option_metadata(opts));
        for (k, v) in &expected {
            match meta.get(k) {
                Some(found) if found == v => {}
                found => {
                    return Err(bad(format!(
                        "a checkpoint of another run: `{k}` is {} here, {v} in this run (pass --force to start again)",
                        found.map_or("missing", String::as_str)
                    )))
                }
            }
        }
        let number = |k: &str| -> Result<usize, VisionError> {
            meta.get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| bad(format!("metadata `{k}` is missing or not a number")))
        };
        let (iteration, step) = (number("iteration")?, number("adam_step")?);
        let runs = number("train_runs")?;
        let wall_s: f64 = meta
            .get("train_wall_s")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| bad("metadata `train_wall_s` is missing or not a number".to_string()))?;
        if iteration > opts.iterations || step != iteration {
            return Err(bad(format!(
                "step {iteration} (optimiser step {step}) does not fit a run of {} steps",
                opts.iterations
            )));
        }
        let log: Vec<TrainLog> = meta
            .get("log")
            .and_then(|l| serde_json::from_str(l).ok())
            .ok_or_else(|| bad("metadata `log` is missing or unreadable".to_string()))?;
        let mut t = t.into_iter();
        let layers = layers_from(&mut t);
        let mut take =
            |n: usize| -> Vec<Vec<f32>> { (0..n).map(|_| t.next().expect("named")).collect() };
        let (m, v) = (take(2 * LAYERS.len()), take(2 * LAYERS.len()));
        Ok(TrainState {
            net: SegmentUNet {
                layers,
                metadata: BTreeMap::new(),
            },
            adam: Adam::from_moments(opts.learning_rate, step as i32, m, v),
            iteration,
            log,
            wall_s,
            runs,
        })
    }
}

/// Trains a network with Adam on random crops of `frames`, from scratch or, with a
/// [`Checkpoint`] to resume, from where an earlier run stopped; `tick` is called after every
/// step with the log line when one is due (every 100 steps). The crops of a step are
/// computed in parallel and their gradients summed in order, so the result does not depend
/// on the thread count, nor on where a run was interrupted.
pub fn train(
    frames: &[TrainFrame],
    opts: &TrainOptions,
    checkpoint: Option<&Checkpoint>,
    mut tick: impl FnMut(usize, Option<&TrainLog>),
) -> Result<(SegmentUNet, Vec<TrainLog>), VisionError> {
    let bad = |message: String| VisionError::Invalid {
        path: std::path::PathBuf::from("training frames"),
        message,
    };
    if frames.is_empty() || opts.batch == 0 || opts.iterations == 0 {
        return Err(bad(format!(
            "{} frames, batch {}, {} iterations: nothing to train on",
            frames.len(),
            opts.batch,
            opts.iterations
        )));
    }
    if opts.crop < MULTIPLE || !opts.crop.is_multiple_of(MULTIPLE) {
        return Err(bad(format!(
            "crop side {} is not a positive multiple of {MULTIPLE}",
            opts.crop
        )));
    }
    for (i, f) in frames.iter().enumerate() {
        let (w, h) = f.frame.dimensions();
        if (w as usize) < MULTIPLE
            || (h as usize) < MULTIPLE
            || f.plate.dimensions() != (w, h)
            || f.mask.dimensions() != (w, h)
        {
            return Err(bad(format!(
                "frame {i}: frame {w}×{h}, plate {:?}, mask {:?}: they must be one size of at least {MULTIPLE}×{MULTIPLE}",
                f.plate.dimensions(),
                f.mask.dimensions()
            )));
        }
    }
    if !frames
        .iter()
        .any(|f| f.mask.as_raw().iter().any(|&v| v > 127))
    {
        return Err(bad("no training frame shows liquid".to_string()));
    }
    let fresh = || TrainState {
        net: SegmentUNet::new(opts.seed),
        adam: Adam::new(
            opts.learning_rate,
            LAYERS
                .iter()
                .flat_map(|&(_, cin, cout, k)| [cout * cin * k * k, cout]),
        ),
        iteration: 0,
        log: Vec::new(),
        wall_s: 0.0,
        runs: 0,
    };
    let mut state = match checkpoint {
        Some(c) if c.resume => {
            if !c.path.exists() {
                return Err(VisionError::invalid(
                    &c.path,
                    "no checkpoint to resume from (run without --resume)",
                ));
            }
            TrainState::load(c, opts)?
        }
        Some(c) if c.path.exists() && !c.replace => {
            return Err(VisionError::invalid(
                &c.path,
                "a checkpoint of an earlier run exists: pass --resume to continue it or --force to start again",
            ))
        }
        _ => fresh(),
    };
    let started = std::time::Instant::now();
    let earlier_wall_s = state.wall_s;
    state.runs += 1;
    let mut log = LossLog::default();
    log.lines = std::mem::take(&mut state.log);
    for it in state.iteration + 1..=opts.iterations {
        let (crops, labels): (Vec<_>, Vec<_>) = (0..opts.batch)
            .into_par_iter()
            .map(|k| {
                let (f, crop) = draw_crop(frames, opts.crop, opts.seed, it, k);
                let t = &frames[f];
                (
                    (inputs(&t.frame, &t.plate, crop), (crop.rows, crop.cols)),
                    labels(&t.mask, &crop),
                )
            })
            .unzip();
        let (loss, grad) = state.net.batch_loss_and_gradient(crops, &labels);
        if !loss.is_finite() {
            return Err(VisionError::Invalid {
                path: std::path::PathBuf::from("training"),
                message: format!("the loss became non-finite at iteration {it}"),
            });
        }
        let progress = (it - 1) as f32 / opts.iterations as f32;
        state.adam.set_learning_rate(
            opts.learning_rate
                * (0.05 + 0.95 * 0.5 * (1.0 + (std::f32::consts::PI * progress).cos())),
        );
        let mut params: Vec<&mut Vec<f32>> = state
            .net
            .layers
            .iter_mut()
            .flat_map(|l| [&mut l.w, &mut l.b])
            .collect();
        let grads: Vec<&Vec<f32>> = grad.iter().flat_map(|l| [&l.w, &l.b]).collect();
        state.adam.update(&mut params, &grads);
        let line = log.add(it, opts.iterations, loss).is_some();
        if let (Some(c), true) = (checkpoint, line) {
            state.iteration = it;
            state.log = log.lines.clone();
            state.wall_s = earlier_wall_s + started.elapsed().as_secs_f64();
            state.save(c, opts)?;
        }
        tick(it, line.then(|| log.lines.last()).flatten());
    }
    let wall_s = earlier_wall_s + started.elapsed().as_secs_f64();
    state
        .net
        .metadata
        .insert("train_wall_s".into(), format!("{wall_s:.1}"));
    state
        .net
        .metadata
        .insert("train_runs".into(), state.runs.to_string());
    Ok((state.net, log.lines))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// The convolution written out as its definition: zero padding, OIHW weights.
    fn conv_reference(l: &ConvWeights, s: Shape, x: &[f32], (h, w): (usize, usize)) -> Vec<f32> {
        let pad = (s.k / 2) as isize;
        let mut y = vec![0.0f32; s.cout * h * w];
        for co in 0..s.cout {
            for yy in 0..h {
                for xx in 0..w {
                    let mut v = l.b[co];
                    for ci in 0..s.cin {
                        for ky in 0..s.k {
                            for kx in 0..s.k {
                                let (sy, sx) = (
                                    yy as isize + ky as isize - pad,
                                    xx as isize + kx as isize - pad,
                                );
                                if sy < 0 || sx < 0 || sy >= h as isize || sx >= w as isize {
                                    continue;
                                }
                                v += l.w[((co * s.cin + ci) * s.k + ky) * s.k + kx]
                                    * x[(ci * h + sy as usize) * w + sx as usize];
                            }
                        }
                    }
                    y[(co * h + yy) * w + xx] = v;
                }
            }
        }
        y
    }

    #[test]
    fn the_convolution_matches_its_definition_over_several_bands() {
        let s = Shape {
            cin: 5,
            cout: 3,
            k: 3,
        };
        let (h, w) = (23usize, 9usize);
        let l = ConvWeights {
            w: random(3 * 5 * 9, 1),
            b: random(3, 2),
        };
        let x = random(5 * h * w, 3);
        // Small bands, so that the band edges are exercised.
        assert!(bands(s, (h, w)).len() == 1);
        let y = conv_forward(&l, s, &x, (h, w), false);
        let r = conv_reference(&l, s, &x, (h, w));
        for (a, b) in y.iter().zip(&r) {
            assert!((a - b).abs() < 1e-4, "{a} {b}");
        }
        // Wide enough to need several bands.
        let s = Shape {
            cin: 64,
            cout: 2,
            k: 3,
        };
        let (h, w) = (40usize, 200usize);
        assert!(bands(s, (h, w)).len() > 2);
        let l = ConvWeights {
            w: random(2 * 64 * 9, 4),
            b: random(2, 5),
        };
        let x = random(64 * h * w, 6);
        let y = conv_forward(&l, s, &x, (h, w), true);
        let r = conv_reference(&l, s, &x, (h, w));
        for (a, b) in y.iter().zip(&r) {
            assert!((a - b.max(0.0)).abs() < 1e-3, "{a} {b}");
        }
    }

    #[test]
    fn the_adjoints_of_the_layers_are_their_transposes() {
        // <A x, v> = <x, Aᵀ v> for im2col, pooling and upsampling.
        let s = Shape {
            cin: 3,
            cout: 1,
            k: 3,
        };
        let (h, w) = (6usize, 8usize);
        let x = random(3 * h * w, 7);
        let col = im2col(&x, s, (h, w), (1, 5));
        let v = random(col.len(), 8);
        let mut back = vec![0.0f32; x.len()];
        col2im_add(&v, &mut back, s, (h, w), (1, 5));
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(a, b)| (a * b) as f64).sum::<f64>();
        assert!((dot(&col, &v) - dot(&x, &back)).abs() < 1e-4);
        let p = pool(&x, 3, (h, w));
        let v = random(p.len(), 9);
        let mut back = vec![0.0f32; x.len()];
        pool_backward_add(&v, &mut back, 3, (h, w));
        assert!((dot(&p, &v) - dot(&x, &back)).abs() < 1e-4);
        let u = upsample(&x, 3, (h, w));
        let v = random(u.len(), 10);
        assert!((dot(&u, &v) - dot(&x, &upsample_backward(&v, 3, (h, w)))).abs() < 1e-4);
    }

    /// A network whose pre-activations all stay far from the ReLU's kink, half of the
    /// channels of each layer on (bias +2) and half off (bias −2), so that finite
    /// differences see both branches without crossing one.
    fn away_from_kinks(seed: u64) -> SegmentUNet {
        let mut n = SegmentUNet::new(seed);
        for l in n.layers.iter_mut() {
            l.w.iter_mut().for_each(|w| *w *= 0.05);
            l.b.iter_mut()
                .enumerate()
                .for_each(|(j, b)| *b = if j % 2 == 0 { 2.0 } else { -2.0 });
        }
        n
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        let net = away_from_kinks(11);
        // Two crops of different sizes: the batch's Dice term couples them.
        let sizes = [(16usize, 24usize), (8, 16)];
        let crops: Vec<(Vec<f32>, (usize, usize))> = sizes
            .iter()
            .enumerate()
            .map(|(k, &(h, w))| (random(INPUTS * h * w, 12 + k as u64), (h, w)))
            .collect();
        let labels: Vec<Vec<f32>> = sizes
            .iter()
            .map(|&(h, w)| {
                (0..h * w)
                    .map(|i| {
                        if (i % w) > 8 && (i / w) < 10 {
                            1.0
                        } else {
                            0.0
                        }
                    })
                    .collect()
            })
            .collect();
        let (_, g) = net.batch_loss_and_gradient(crops.clone(), &labels);
        // Along a random direction of each layer's weights and biases: every entry counts.
        for layer in 0..LAYERS.len() {
            let dw = random(net.layers[layer].w.len(), 100 + layer as u64);
            let db = random(net.layers[layer].b.len(), 200 + layer as u64);
            let dot =
                |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(a, b)| (a * b) as f64).sum::<f64>();
            let predicted = dot(&dw, &g[layer].w) + dot(&db, &g[layer].b);
            let at = |t: f32| {
                let mut n = net.clone();
                let l = &mut n.layers[layer];
                l.w.iter_mut().zip(&dw).for_each(|(v, d)| *v += t * d);
                l.b.iter_mut().zip(&db).for_each(|(v, d)| *v += t * d);
                n.batch_loss_and_gradient(crops.clone(), &labels).0
            };
            let eps = 1e-2f32;
            let fd = (at(eps) - at(-eps)) / (2.0 * eps as f64);
            assert!(
                (fd - predicted).abs() < 1e-2 * fd.abs().max(predicted.abs()) + 1e-6,
                "layer {}: finite difference {fd:.6e}, gradient {predicted:.6e}",
                LAYERS[layer].0
            );
        }
        // The off channels pass no gradient: the layer after sees zeros from them.
        let (_, _, cout, _) = LAYERS[0];
        assert!(g[0].b.iter().skip(1).step_by(2).all(|&v| v == 0.0));
        assert!(g[0].b.iter().step_by(2).any(|&v| v != 0.0) && cout > 1);
    }

    #[test]
    fn the_loss_gradient_matches_finite_differences() {
        let z = random(50, 13).iter().map(|v| 3.0 * v).collect::<Vec<_>>();
        let y: Vec<f32> = (0..50).map(|i| (i % 3 == 0) as u8 as f32).collect();
        let (_, dz) = bce_dice(&z, &y);
        for i in [0usize, 1, 17, 49] {
            let at = |d: f32| {
                let mut z = z.clone();
                z[i] += d;
                bce_dice(&z, &y).0
            };
            let fd = (at(1e-3) - at(-1e-3)) / 2e-3;
            assert!(
                (fd - dz[i] as f64).abs() < 1e-4 * fd.abs().max(1e-3),
                "{i}: {fd} {}",
                dz[i]
            );
        }
    }

    #[test]
    fn training_learns_to_see_a_refracting_disc_it_was_not_trained_on() {
        use crate::segment_net::tests::lens;
        let frames: Vec<TrainFrame> = [(18.0, 14.0), (40.0, 24.0), (26.0, 28.0), (50.0, 12.0)]
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let (plate, frame, mask) = lens(*c, 1.5 + k as f32);
                TrainFrame {
                    frame,
                    plate: std::sync::Arc::new(plate),
                    mask,
                }
            })
            .collect();
        let opts = TrainOptions {
            iterations: 150,
            batch: 4,
            crop: 32,
            learning_rate: 3e-3,
            seed: 1,
        };
        let (net, log) = train(&frames, &opts, None, |_, _| {}).unwrap();
        assert_eq!(log.last().unwrap().iteration, 150);
        assert!(log.last().unwrap().loss < log[0].loss, "{log:?}");
        // A frame 64 × 40 is padded to 64 × 40 (a multiple of 8); one 61 × 37 too.
        let (plate, frame, mask) = lens((30.0, 20.0), 2.8);
        let p = net.probability_map(&frame, &plate);
        let seen = GrayImage::from_fn(64, 40, |x, y| {
            image::Luma([if p.get_pixel(x, y).0[0] > 127 { 255 } else { 0 }])
        });
        let iou = crate::metrics::mask_iou(&seen, &mask);
        assert!(iou > 0.6, "IoU {iou:.3}");
        let cut = |img: &RgbImage| image::imageops::crop_imm(img, 0, 0, 61, 37).to_image();
        let small = net.probability_map(&cut(&frame), &cut(&plate));
        assert_eq!(small.dimensions(), (61, 37));
        assert_eq!(
            net.probability_map(&RgbImage::new(0, 0), &RgbImage::new(0, 0))
                .dimensions(),
            (0, 0)
        );
        // Nothing is seen where the frame is the plate.
        let empty = net.probability_map(&plate, &plate);
        let fp = empty.pixels().filter(|q| q.0[0] > 127).count();
        assert!(fp < 20, "{fp} pixels of a frame without liquid");
        // The same run on one thread gives the same weights.
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let short = TrainOptions {
            iterations: 3,
            ..opts
        };
        let (a, _) = train(&frames, &short, None, |_, _| {}).unwrap();
        let (b, _) = one
            .install(|| train(&frames, &short, None, |_, _| {}))
            .unwrap();
        assert!(a.layers == b.layers, "the thread count changed the weights");
    }

    #[test]
    fn models_round_trip_and_other_files_are_refused_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("unet.safetensors");
        let mut net = SegmentUNet::new(5);
        net.metadata.insert("iterations".into(), "7".into());
        net.save(&path).unwrap();
        let mut back = SegmentUNet::load(&path).unwrap();
        assert_eq!(
            back.metadata.remove("format").as_deref(),
            Some(MODEL_FORMAT)
        );
        assert_eq!(back, net);
        // The per-pixel segmenter is another architecture; the loader of `--segment-model`
        // tells the two apart.
        let pixel = dir.path().join("pixel.safetensors");
        crate::segment_net::SegmentNet::new(1).save(&pixel).unwrap();
        let e = SegmentUNet::load(&pixel).unwrap_err().to_string();
        assert!(
            e.contains("pixel.safetensors") && e.contains("not a convolutional segmentation model"),
            "{e}"
        );
        let (frame, plate) = (RgbImage::new(16, 8), RgbImage::new(16, 8));
        for p in [&path, &pixel] {
            let m = crate::segment::load_segmenter(p).unwrap();
            assert_eq!(m.probability_map(&frame, &plate).dimensions(), (16, 8));
        }
        let depth = dir.path().join("depth.safetensors");
        crate::learned::DepthNet::new(1).save(&depth).unwrap();
        let e = crate::segment::load_segmenter(&depth)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("depth.safetensors") && e.contains("not a segmentation model"),
            "{e}"
        );
        let junk = dir.path().join("junk.safetensors");
        std::fs::write(&junk, b"not a model").unwrap();
        let e = crate::segment::load_segmenter(&junk)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("junk.safetensors") && e.contains("not a safetensors"),
            "{e}"
        );
        // The right format with another architecture (a narrower first layer).
        let narrow = dir.path().join("narrow.safetensors");
        let mut tensors: Vec<(String, &[f32], Vec<usize>)> = Vec::new();
        let small = vec![0.0f32; 8 * INPUTS * 9];
        tensors.push(("enc1a.weight".into(), &small, vec![8, INPUTS, 3, 3]));
        write_model(&narrow, &UNET_MODEL, &BTreeMap::new(), &tensors).unwrap();
        let e = SegmentUNet::load(&narrow).unwrap_err().to_string();
        assert!(
            e.contains("narrow.safetensors") && e.contains("another architecture"),
            "{e}"
        );
        assert_eq!(SegmentUNet::shipped().layers.len(), LAYERS.len());
    }

    #[test]
    fn a_killed_training_resumes_bit_for_bit_from_its_checkpoint() {
        use crate::segment_net::tests::lens;
        let frames: Vec<TrainFrame> = [(18.0, 14.0), (40.0, 24.0)]
            .iter()
            .map(|c| {
                let (plate, frame, mask) = lens(*c, 2.0);
                TrainFrame {
                    frame,
                    plate: std::sync::Arc::new(plate),
                    mask,
                }
            })
            .collect();
        let opts = TrainOptions {
            iterations: 230,
            batch: 1,
            crop: 16,
            ..Default::default()
        };
        let dir = tempfile::tempdir().unwrap();
        let checkpoint = |name: &str, resume: bool| Checkpoint {
            path: dir.path().join(name),
            resume,
            replace: false,
            metadata: [("data_sha256".to_string(), "abc".to_string())].into(),
        };
        let (straight, straight_log) = train(&frames, &opts, None, |_, _| {}).unwrap();
        // Killed at step 150: the checkpoint of step 100 remains.
        let killed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            train(&frames, &opts, Some(&checkpoint("c", false)), |it, _| {
                assert!(it < 150, "killed");
            })
        }));
        assert!(killed.is_err());
        // Without --resume an existing checkpoint is not overwritten.
        let e = train(&frames, &opts, Some(&checkpoint("c", false)), |_, _| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("--resume") && e.contains("c"), "{e}");
        let mut steps = Vec::new();
        let (resumed, resumed_log) =
            train(&frames, &opts, Some(&checkpoint("c", true)), |it, _| {
                steps.push(it)
            })
            .unwrap();
        assert_eq!(steps.first(), Some(&101));
        assert!(
            resumed.layers == straight.layers,
            "resuming changed the weights"
        );
        assert_eq!(resumed_log, straight_log);
        assert_eq!(resumed.metadata["train_runs"], "2");
        // A checkpoint of other options or data is refused, naming the difference.
        let other = TrainOptions {
            seed: 9,
            ..opts.clone()
        };
        let e = train(&frames, &other, Some(&checkpoint("c", true)), |_, _| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("`seed` is 0 here, 9 in this run"), "{e}");
        let mut changed = checkpoint("c", true);
        changed.metadata.insert("data_sha256".into(), "def".into());
        let e = train(&frames, &opts, Some(&changed), |_, _| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("`data_sha256` is abc here"), "{e}");
        // Resuming a finished run gives its network at once.
        let (again, _) = train(&frames, &opts, Some(&checkpoint("c", true)), |_, _| {
            panic!("no step is left")
        })
        .unwrap();
        assert!(again.layers == straight.layers);
        let e = train(&frames, &opts, Some(&checkpoint("none", true)), |_, _| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("no checkpoint to resume"), "{e}");
    }
}

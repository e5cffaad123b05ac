//! The pieces of the small per-pixel networks of this crate ([`crate::learned`]'s depth
//! network and [`crate::segment_net`]'s segmenter): dense layers over rows of features, their
//! exact backpropagation, Adam (also used by [`crate::segment_unet`]), and model files
//! (safetensors with a `format` key in the metadata). Written by hand because the networks are a few thousand weights evaluated on
//! the CPU: a tensor framework would add a large dependency for three matrix products.

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::VisionError;

/// `n` rows of `input` (n × i, row-major) through a dense layer (w: o × i, b: o).
pub(crate) fn dense(
    input: &[f32],
    n: usize,
    w: &[f32],
    b: &[f32],
    (o, i): (usize, usize),
) -> Vec<f32> {
    let mut out = vec![0.0f32; n * o];
    for r in 0..n {
        let x = &input[r * i..(r + 1) * i];
        for c in 0..o {
            let row = &w[c * i..(c + 1) * i];
            out[r * o + c] = b[c] + row.iter().zip(x).map(|(a, b)| a * b).sum::<f32>();
        }
    }
    out
}

/// The layer shapes (out, in) of both networks: three dense layers, tanh after the first two.
pub(crate) type Shapes = [(usize, usize); 3];

/// Glorot-uniform weights and zero biases for `shapes`, from `seed`.
pub(crate) fn glorot(shapes: &Shapes, seed: u64) -> ([Vec<f32>; 3], [Vec<f32>; 3]) {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let w = shapes.map(|(o, i)| {
        let a = (6.0 / (o + i) as f32).sqrt();
        (0..o * i).map(|_| rng.random_range(-a..a)).collect()
    });
    (w, shapes.map(|(o, _)| vec![0.0; o]))
}

/// A dense layer's product: [`dense`] or [`dense_gemm`].
pub(crate) type Product = fn(&[f32], usize, &[f32], &[f32], (usize, usize)) -> Vec<f32>;

/// The activations of a forward pass over n rows (row-major n × channels).
pub(crate) struct Activations {
    pub h1: Vec<f32>,
    pub h2: Vec<f32>,
    /// The last layer's output, before any output function.
    pub out: Vec<f32>,
}

/// `n` rows of `x` through the three layers, tanh after the first two.
pub(crate) fn forward(
    x: &[f32],
    n: usize,
    (w, b): (&[Vec<f32>; 3], &[Vec<f32>; 3]),
    shapes: &Shapes,
    product: Product,
) -> Activations {
    let mut h1 = product(x, n, &w[0], &b[0], shapes[0]);
    h1.iter_mut().for_each(|v| *v = v.tanh());
    let mut h2 = product(&h1, n, &w[1], &b[1], shapes[1]);
    h2.iter_mut().for_each(|v| *v = v.tanh());
    let out = product(&h2, n, &w[2], &b[2], shapes[2]);
    Activations { h1, h2, out }
}

/// The gradients of the weights and biases from dL/d(out) `d_out`, with `extra[k]` added
/// to dL/d(h_{k+1}) (a loss on the hidden features themselves, as eq. 12's).
pub(crate) fn backward(
    x: &[f32],
    a: &Activations,
    d_out: &[f32],
    n: usize,
    w: &[Vec<f32>; 3],
    shapes: &Shapes,
    extra: [Option<&[f32]>; 2],
) -> ([Vec<f32>; 3], [Vec<f32>; 3]) {
    let mut gw = shapes.map(|(o, i)| vec![0.0f32; o * i]);
    let mut gb = shapes.map(|(o, _)| vec![0.0f32; o]);
    let [gw0, gw1, gw2] = &mut gw;
    let [gb0, gb1, gb2] = &mut gb;
    // Through tanh: d/dz = (dL/dh + extra)·(1 − h²).
    let through_tanh = |d: &mut [f32], h: &[f32], extra: Option<&[f32]>| match extra {
        Some(e) => {
            for (d, (e, h)) in d.iter_mut().zip(e.iter().zip(h)) {
                *d = (*d + e) * (1.0 - h * h);
            }
        }
        None => {
            for (d, h) in d.iter_mut().zip(h) {
                *d *= 1.0 - h * h;
            }
        }
    };
    let mut d_h2 = dense_backward(&a.h2, d_out, n, &w[2], shapes[2], gw2, gb2);
    through_tanh(&mut d_h2, &a.h2, extra[1]);
    let mut d_h1 = dense_backward(&a.h1, &d_h2, n, &w[1], shapes[1], gw1, gb1);
    through_tanh(&mut d_h1, &a.h1, extra[0]);
    dense_backward(x, &d_h1, n, &w[0], shapes[0], gw0, gb0);
    (gw, gb)
}

/// [`dense`] as one matrix product by nalgebra's GEMM (blocked and vectorised by the
/// `matrixmultiply` crate): the learned segmenter runs its network on every pixel of every
/// frame, where the row-by-row dot products of [`dense`] cost several times more. The sums
/// run in another order, so the bits differ from [`dense`]'s.
pub(crate) fn dense_gemm(
    input: &[f32],
    n: usize,
    w: &[f32],
    b: &[f32],
    (o, i): (usize, usize),
) -> Vec<f32> {
    // Column-major, as nalgebra stores matrices: the inputs (n × i, row-major) are the
    // i × n matrix Xᵀ, and the o × n product W·Xᵀ is the n × o row-major output.
    let weights = nalgebra::DMatrix::from_row_slice(o, i, w);
    let x = nalgebra::DMatrixView::from_slice(input, i, n);
    let mut out = nalgebra::DMatrix::<f32>::zeros(o, n);
    out.gemm(1.0, &weights, &x, 0.0);
    let mut out: Vec<f32> = out.data.into();
    for row in out.chunks_exact_mut(o) {
        for (v, b) in row.iter_mut().zip(b) {
            *v += b;
        }
    }
    out
}

/// Backpropagates dL/d(dense output) through a dense layer: adds weight and bias gradients
/// and returns dL/d(input).
pub(crate) fn dense_backward(
    input: &[f32],
    d_out: &[f32],
    n: usize,
    w: &[f32],
    (o, i): (usize, usize),
    gw: &mut [f32],
    gb: &mut [f32],
) -> Vec<f32> {
    let mut d_in = vec![0.0f32; n * i];
    for r in 0..n {
        let x = &input[r * i..(r + 1) * i];
        for c in 0..o {
            let g = d_out[r * o + c];
            if g == 0.0 {
                continue;
            }
            gb[c] += g;
            for j in 0..i {
                gw[c * i + j] += g * x[j];
                d_in[r * i + j] += g * w[c * i + j];
            }
        }
    }
    d_in
}

/// The segmenters' training log: every 100 steps and at the last, a line with the mean loss
/// of the steps since the line before.
#[derive(Default)]
pub(crate) struct LossLog {
    sum: f64,
    count: usize,
    pub lines: Vec<crate::segment_net::TrainLog>,
}

impl LossLog {
    /// Adds the loss of step `it` of `iterations`; returns the line when one is due.
    pub(crate) fn add(
        &mut self,
        it: usize,
        iterations: usize,
        loss: f64,
    ) -> Option<&crate::segment_net::TrainLog> {
        self.sum += loss;
        self.count += 1;
        if !it.is_multiple_of(100) && it != iterations {
            return None;
        }
        self.lines.push(crate::segment_net::TrainLog {
            iteration: it,
            loss: (self.sum / self.count as f64) as f32,
        });
        (self.sum, self.count) = (0.0, 0);
        self.lines.last()
    }
}

/// Adam (β₁ = 0.9, β₂ = 0.999, ε = 1e-8) over a list of parameter vectors.
pub(crate) struct Adam {
    learning_rate: f32,
    step: i32,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl Adam {
    /// Moments for parameter vectors of these lengths.
    pub(crate) fn new(learning_rate: f32, lengths: impl IntoIterator<Item = usize>) -> Adam {
        let m: Vec<Vec<f32>> = lengths.into_iter().map(|n| vec![0.0; n]).collect();
        Adam {
            learning_rate,
            step: 0,
            v: m.clone(),
            m,
        }
    }

    /// The step count and the first and second moments, for a checkpoint.
    pub(crate) fn moments(&self) -> (i32, &[Vec<f32>], &[Vec<f32>]) {
        (self.step, &self.m, &self.v)
    }

    /// An optimiser that continues from [`Adam::moments`].
    pub(crate) fn from_moments(
        learning_rate: f32,
        step: i32,
        m: Vec<Vec<f32>>,
        v: Vec<Vec<f32>>,
    ) -> Adam {
        Adam {
            learning_rate,
            step,
            m,
            v,
        }
    }

    /// Sets the learning rate of the following updates (a schedule).
    pub(crate) fn set_learning_rate(&mut self, learning_rate: f32) {
        self.learning_rate = learning_rate;
    }

    /// One update of `params` (in the order given to [`Adam::new`]) by `grads`.
    pub(crate) fn update(&mut self, params: &mut [&mut Vec<f32>], grads: &[&Vec<f32>]) {
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        self.step += 1;
        let (c1, c2) = (1.0 - b1.powi(self.step), 1.0 - b2.powi(self.step));
        for (k, (param, grad)) in params.iter_mut().zip(grads).enumerate() {
            let (m, v) = (&mut self.m[k], &mut self.v[k]);
            for j in 0..grad.len() {
                m[j] = b1 * m[j] + (1.0 - b1) * grad[j];
                v[j] = b2 * v[j] + (1.0 - b2) * grad[j] * grad[j];
                param[j] -= self.learning_rate * (m[j] / c1) / ((v[j] / c2).sqrt() + eps);
            }
        }
    }
}

/// A model file's tensors, in the order asked for, and its metadata.
pub(crate) type ModelContents = (Vec<Vec<f32>>, BTreeMap<String, String>);

impl Adam {
    /// One update of the three layers' weights and biases (the order of
    /// [`Adam::new`] over `w0, b0, w1, b1, w2, b2`).
    pub(crate) fn update_layers(
        &mut self,
        (w, b): (&mut [Vec<f32>; 3], &mut [Vec<f32>; 3]),
        (gw, gb): (&[Vec<f32>; 3], &[Vec<f32>; 3]),
    ) {
        let [w0, w1, w2] = w;
        let [b0, b1, b2] = b;
        self.update(
            &mut [w0, b0, w1, b1, w2, b2],
            &[&gw[0], &gb[0], &gw[1], &gb[1], &gw[2], &gb[2]],
        );
    }
}

/// What a model file of one kind is: its `format` key and how errors call it.
pub(crate) struct ModelKind {
    pub format: &'static str,
    /// "a reconstruction depth model", as errors say it.
    pub what: &'static str,
}

/// The `format` metadata of a model file, if it is a safetensors file with one.
pub(crate) fn model_format(bytes: &[u8]) -> Option<String> {
    let (_, meta) = SafeTensors::read_metadata(bytes).ok()?;
    meta.metadata().as_ref()?.get("format").cloned()
}

/// Reads the f32 tensors `names` (each with its number of values) of a model file of `kind`
/// and its metadata; errors name `path` and say what is wrong (not a safetensors file,
/// another format or architecture, a missing or misshapen tensor, a non-finite value).
pub(crate) fn read_model(
    bytes: &[u8],
    path: &Path,
    kind: &ModelKind,
    names: &[(String, usize)],
) -> Result<ModelContents, VisionError> {
    let bad = |m: String| VisionError::invalid(path, m);
    let (_, meta) = SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a safetensors model file: {e}")))?;
    let metadata: BTreeMap<String, String> = meta
        .metadata()
        .clone()
        .map(|m| m.into_iter().collect())
        .unwrap_or_default();
    match metadata.get("format") {
        Some(f) if f == kind.format => {}
        Some(f) => {
            return Err(bad(format!(
                "a `{f}` model, not {} ({})",
                kind.what, kind.format
            )))
        }
        None => {
            return Err(bad(format!(
                "no `format` metadata: not {} ({}); a CConv or energy model goes to --model",
                kind.what, kind.format
            )))
        }
    }
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("{e}")))?;
    let mut out = Vec::with_capacity(names.len());
    for (name, len) in names {
        let t = st
            .tensor(name)
            .map_err(|_| bad(format!("tensor `{name}` is missing")))?;
        if t.dtype() != Dtype::F32 || t.shape().iter().product::<usize>() != *len {
            return Err(bad(format!(
                "tensor `{name}`: {:?} {:?}, expected F32 with {len} values (another architecture)",
                t.dtype(),
                t.shape()
            )));
        }
        let values: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if values.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("tensor `{name}` has non-finite values")));
        }
        out.push(values);
    }
    Ok((out, metadata))
}

/// Writes f32 tensors (name, values, shape) and the metadata, with `kind`'s format,
/// atomically.
pub(crate) fn write_model(
    path: &Path,
    kind: &ModelKind,
    metadata: &BTreeMap<String, String>,
    tensors: &[(String, &[f32], Vec<usize>)],
) -> Result<(), VisionError> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, v, _)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((n, _, s), d)| {
            (
                n.clone(),
                TensorView::new(Dtype::F32, s.clone(), d).expect("shape matches"),
            )
        })
        .collect();
    let mut meta: std::collections::HashMap<String, String> =
        metadata.clone().into_iter().collect();
    meta.insert("format".into(), kind.format.into());
    let data = safetensors::serialize(views, Some(meta))
        .map_err(|e| VisionError::invalid(path, format!("cannot serialise: {e}")))?;
    rivulet_particles::atomic_write(path, |w| w.write_all(&data))
        .map_err(|e| VisionError::io(path, e))
}

/// FNV-1a over the bits of the weights: a short digest that stands for a model in a
/// reconstruction's recorded parameters.
pub(crate) fn digest<'a>(values: impl IntoIterator<Item = &'a Vec<f32>>) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for v in values.into_iter().flatten() {
        for byte in v.to_bits().to_le_bytes() {
            h = (h ^ byte as u64).wrapping_mul(0x100000001b3);
        }
    }
    h
}

/// The finite-difference check of both networks' hand-written gradients.
#[cfg(test)]
pub(crate) mod gradient_check {
    /// Central differences (step 1e-3) of `loss` over the weights (`weights`: layer, index)
    /// and biases (`biases`) of the network whose parameters `params` gives, against the
    /// analytic gradients `(gw, gb)`: within 2 % or `absolute`. `loss` takes the parameters
    /// perturbed.
    pub(crate) fn assert_matches(
        params: (&[Vec<f32>; 3], &[Vec<f32>; 3]),
        (gw, gb): (&[Vec<f32>; 3], &[Vec<f32>; 3]),
        loss: impl Fn(&[Vec<f32>; 3], &[Vec<f32>; 3]) -> f64,
        weights: &[(usize, usize)],
        biases: &[(usize, usize)],
        absolute: f64,
    ) {
        let h = 1e-3f32;
        let picks = weights
            .iter()
            .map(|p| (true, *p))
            .chain(biases.iter().map(|p| (false, *p)));
        for (is_weight, (layer, idx)) in picks {
            let (mut up, mut down) = (
                (params.0.clone(), params.1.clone()),
                (params.0.clone(), params.1.clone()),
            );
            let (u, d) = if is_weight {
                (&mut up.0[layer][idx], &mut down.0[layer][idx])
            } else {
                (&mut up.1[layer][idx], &mut down.1[layer][idx])
            };
            *u += h;
            *d -= h;
            let fd = (loss(&up.0, &up.1) - loss(&down.0, &down.1)) / (2.0 * h as f64);
            let an = if is_weight {
                gw[layer][idx]
            } else {
                gb[layer][idx]
            } as f64;
            let name = if is_weight { "w" } else { "b" };
            assert!(
                (fd - an).abs() <= 2e-2 * an.abs().max(fd.abs()) + absolute,
                "{name}{layer}[{idx}]: finite difference {fd}, analytic {an}"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_matrix_product_gives_the_dot_products_of_dense() {
        let (n, o, i) = (37, 5, 7);
        let x: Vec<f32> = (0..n * i)
            .map(|k| ((k * 13) % 17) as f32 / 7.0 - 1.0)
            .collect();
        let w: Vec<f32> = (0..o * i)
            .map(|k| ((k * 5) % 11) as f32 / 5.0 - 1.0)
            .collect();
        let b: Vec<f32> = (0..o).map(|k| k as f32 * 0.25).collect();
        let slow = dense(&x, n, &w, &b, (o, i));
        let fast = dense_gemm(&x, n, &w, &b, (o, i));
        assert_eq!(slow.len(), fast.len());
        for (a, b) in slow.iter().zip(&fast) {
            assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "{a} vs {b}");
        }
    }
}

//! The continuous convolution (Ummenhofer et al., ICLR 2020):
//! `out_i = b + Σ_{j ∈ N(i)} w(|x_j − x_i|²/R²) · f_j ⊗ K(Λ((x_j − x_i)/R))`,
//! with a 4×4×4 filter K read trilinearly (see [`crate::mapping`]).
//!
//! Written by hand because no maintained Rust crate has it. As Open3D's CPU kernel, each
//! output point scatters its neighbours' features into an im2col row of 64·Cin values (8
//! trilinear taps × Cin per neighbour), and one GEMM against the (64·Cin)×Cout filter
//! gives the output. Unlike Open3D, the rows are built and consumed in cache-sized blocks,
//! never stored for the whole point set, and the backward pass also gives gradients for
//! the positions. The backward pass builds the transposed rows (each input point gathers
//! its output points' gradients, 64·Cout values) once per block and takes both the feature
//! and the filter gradient from them, so a layer's backward costs one scatter, not two.
//!
//! Every reduction runs in a fixed order, so results do not depend on the thread count.

use rayon::prelude::*;
use rivulet_neighbors::{split_by_offsets, CellList, NeighborLists};

use crate::gemm;
use crate::gemm_bf16;
use crate::mapping::{taps, taps_with_gradient, Taps, FILTER_CELLS};

/// The neighbour pairs of one convolution and their filter taps, computed once per point
/// configuration and shared by every layer that convolves over the same pairs.
pub struct ConvPairs {
    /// The convolution radius R.
    pub radius: f32,
    pub n_out: usize,
    pub n_in: usize,
    /// Pairs of output point `i` are `offsets[i]..offsets[i + 1]`.
    pub offsets: Vec<u32>,
    /// The input point of each pair.
    pub sources: Vec<u32>,
    /// (x_j − x_i) / R of each pair.
    pub relative: Vec<[f32; 3]>,
    pub taps: Vec<Taps>,
    /// The pairs grouped by input point (`by_source_offsets`, `by_source`), each group in
    /// increasing output index: the transposed neighbour lists, for gradients that
    /// flow back to the inputs without write conflicts.
    by_source_offsets: Vec<u32>,
    by_source: Vec<u32>,
    /// The output point and the taps of each pair in that grouped order: the transposed
    /// scatter reads them sequentially (through `by_source` the taps are a random walk
    /// over megabytes, and cache misses dominated the gather).
    by_source_targets: Vec<u32>,
    by_source_taps: Vec<Taps>,
}

impl ConvPairs {
    /// The neighbour lists behind the pairs, without copying them.
    pub fn into_lists(self) -> NeighborLists {
        NeighborLists {
            offsets: self.offsets,
            indices: self.sources,
        }
    }

    /// Finds the pairs within `radius` (strictly closer) between `out_points` and
    /// `in_points`; with `exclude_self` (the same set on both sides) a point is not its
    /// own neighbour.
    pub fn search(
        out_points: &[[f32; 3]],
        in_points: &[[f32; 3]],
        radius: f32,
        exclude_self: bool,
    ) -> ConvPairs {
        let lists = if in_points.is_empty() || out_points.is_empty() {
            NeighborLists {
                offsets: vec![0; out_points.len() + 1],
                indices: Vec::new(),
            }
        } else {
            let ins: Vec<glam::Vec3> = in_points.iter().map(|p| glam::Vec3::from(*p)).collect();
            let outs: Vec<glam::Vec3> = out_points.iter().map(|p| glam::Vec3::from(*p)).collect();
            CellList::new(&ins, radius).neighbors(&outs, radius, exclude_self)
        };
        ConvPairs::from_lists(out_points, in_points, &lists, radius)
    }

    /// Builds the taps of given neighbour lists (queries = output points).
    pub fn from_lists(
        out_points: &[[f32; 3]],
        in_points: &[[f32; 3]],
        lists: &NeighborLists,
        radius: f32,
    ) -> ConvPairs {
        let n_out = out_points.len();
        let n_in = in_points.len();
        let offsets: Vec<u32> = lists.offsets.clone();
        let sources: Vec<u32> = lists.indices.clone();
        let pairs = sources.len();
        let inv_r = 1.0 / radius;
        let mut relative = vec![[0.0f32; 3]; pairs];
        let mut pair_taps = vec![Taps::default(); pairs];
        let mut targets = vec![0u32; pairs];
        // Split the pair arrays at output-point boundaries so each task owns its rows.
        let chunk = 256;
        let jobs: Vec<_> = split_by_offsets(&offsets, &mut relative, chunk)
            .into_iter()
            .zip(split_by_offsets(&offsets, &mut pair_taps, chunk))
            .zip(split_by_offsets(&offsets, &mut targets, chunk))
            .enumerate()
            .map(|(c, ((r, t), g))| (c * chunk, ((c + 1) * chunk).min(n_out), r, t, g))
            .collect();
        jobs.into_par_iter()
            .for_each(|(start, end, rel, tps, tgt)| {
                let base = offsets[start] as usize;
                for i in start..end {
                    let xi = out_points[i];
                    for p in offsets[i] as usize..offsets[i + 1] as usize {
                        let xj = in_points[sources[p] as usize];
                        let r = [
                            (xj[0] - xi[0]) * inv_r,
                            (xj[1] - xi[1]) * inv_r,
                            (xj[2] - xi[2]) * inv_r,
                        ];
                        rel[p - base] = r;
                        tps[p - base] = taps(r);
                        tgt[p - base] = i as u32;
                    }
                }
            });
        // Counting sort of the pairs by source (stable, so targets stay increasing).
        let mut by_source_offsets = vec![0u32; n_in + 1];
        for &s in &sources {
            by_source_offsets[s as usize + 1] += 1;
        }
        for j in 0..n_in {
            by_source_offsets[j + 1] += by_source_offsets[j];
        }
        let mut fill = by_source_offsets.clone();
        let mut by_source = vec![0u32; pairs];
        for (p, &s) in sources.iter().enumerate() {
            by_source[fill[s as usize] as usize] = p as u32;
            fill[s as usize] += 1;
        }
        let by_source_targets: Vec<u32> = by_source.iter().map(|&p| targets[p as usize]).collect();
        let by_source_taps: Vec<Taps> = by_source.iter().map(|&p| pair_taps[p as usize]).collect();
        ConvPairs {
            radius,
            n_out,
            n_in,
            offsets,
            sources,
            relative,
            taps: pair_taps,
            by_source_offsets,
            by_source,
            by_source_targets,
            by_source_taps,
        }
    }

    /// The number of pairs.
    pub fn len(&self) -> usize {
        self.sources.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sources.is_empty()
    }

    /// The neighbour count of output point `i`.
    pub fn count(&self, i: usize) -> usize {
        (self.offsets[i + 1] - self.offsets[i]) as usize
    }

    fn pair_range(&self, i: usize) -> std::ops::Range<usize> {
        self.offsets[i] as usize..self.offsets[i + 1] as usize
    }
}

/// The shape of a continuous convolution: its filter is (64·`cin`)×`cout` row-major
/// (filter cell, input channel; output channel), its bias `cout` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ContinuousConv {
    pub cin: usize,
    pub cout: usize,
    /// How this layer's matrix products round their inputs (f32 unless set).
    pub precision: MatmulPrecision,
}

/// The precision of a convolution's matrix products (the im2col product and its two
/// gradients).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatmulPrecision {
    /// Single precision throughout.
    #[default]
    F32,
    /// Inputs rounded to bfloat16, products summed in f32 (mixed-precision training):
    /// about 1.7× the product rate on CPUs with AVX512-BF16, emulated elsewhere.
    Bf16,
}

/// Gradients a backward pass may return besides the filter's and the bias'.
#[derive(Default)]
pub struct ConvInputGradients {
    /// ∂L/∂features, n_in × cin.
    pub features: Option<Vec<f32>>,
    /// ∂L/∂output positions and ∂L/∂input positions.
    pub out_positions: Option<Vec<[f32; 3]>>,
    pub in_positions: Option<Vec<[f32; 3]>>,
}

/// Rows per im2col block: about 2 MiB of buffer, which stays in cache between the
/// scatter and the GEMM; from 64 rows up, rounded to the nearest whole multiple of 96 (at
/// least 96: the height of faer's AVX-512 f32 micro-kernel; 85 rows left a tenth of each
/// pass empty: 1.05× training iterations per second).
fn block_rows(row_len: usize) -> usize {
    let rows = ((1usize << 19) / row_len.max(1)).clamp(16, 1024);
    if rows >= 64 {
        (rows + 48) / 96 * 96
    } else {
        rows
    }
}

thread_local! {
    /// Per-thread im2col buffer, reused across calls (fresh multi-MiB buffers cost page
    /// faults on every call).
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's scratch buffer of `len` values (contents unspecified).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        if s.len() < len {
            s.resize(len, 0.0);
        }
        f(&mut s[..len])
    })
}

/// The SIMD level of the im2col kernel: AVX-512 (x86-64-v4) or AVX2 with FMA (v3) when
/// the CPU has them, detected at run time (std caches the answer), else scalar code.
fn simd_level() -> pulp::Arch {
    pulp::Arch::new()
}

/// Fixed number of partial filter-gradient accumulators (independent of the thread
/// count, so the sum order is too).
const GRADIENT_GROUPS: usize = 8;

/// `dst += parts[0] + parts[1] + …`, each element summed in that order (so the result does
/// not depend on the thread count), in parallel over chunks of `dst`.
fn add_in_order(dst: &mut [f32], parts: &[Vec<f32>]) {
    const CHUNK: usize = 1 << 14;
    dst.par_chunks_mut(CHUNK).enumerate().for_each(|(k, d)| {
        for part in parts {
            for (x, &p) in d.iter_mut().zip(&part[k * CHUNK..]) {
                *x += p;
            }
        }
    });
}

/// The right-hand side B (k×n) of a layer's products `A · B`, at the layer's precision:
/// f32 as given, or rounded and packed for the bf16 kernels once per call.
enum Rhs<'a> {
    F32 { b: &'a [f32], k: usize, n: usize },
    Bf16(gemm_bf16::PackedRhs),
}

impl<'a> Rhs<'a> {
    fn new(precision: MatmulPrecision, b: &'a [f32], k: usize, n: usize) -> Self {
        match precision {
            MatmulPrecision::F32 => Rhs::F32 { b, k, n },
            MatmulPrecision::Bf16 => Rhs::Bf16(gemm_bf16::PackedRhs::new(b, k, n)),
        }
    }

    /// C (m×n) = [C +] A (m×k) · B.
    fn a_b(&self, c: &mut [f32], a: &[f32], m: usize, add: bool) {
        match self {
            Rhs::F32 { b, k, n } => gemm::a_b(c, a, b, m, *k, *n, add),
            Rhs::Bf16(b) => gemm_bf16::a_b(c, a, b, m, add),
        }
    }
}

impl ContinuousConv {
    pub fn new(cin: usize, cout: usize) -> Self {
        ContinuousConv {
            cin,
            cout,
            precision: MatmulPrecision::F32,
        }
    }

    /// This layer with its products at `precision`.
    pub fn with_precision(self, precision: MatmulPrecision) -> Self {
        ContinuousConv { precision, ..self }
    }

    fn bf16(&self) -> bool {
        self.precision == MatmulPrecision::Bf16
    }

    /// C (k×n) += Aᵀ · B (A m×k, B m×n) at this layer's precision.
    #[allow(clippy::too_many_arguments)]
    fn at_b(&self, c: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize) {
        match self.precision {
            MatmulPrecision::F32 => gemm::at_b(c, a, b, m, k, n, true),
            MatmulPrecision::Bf16 => gemm_bf16::at_b(c, a, b, m, k, n, true),
        }
    }

    pub fn filter_len(&self) -> usize {
        FILTER_CELLS * self.cin * self.cout
    }

    /// Parameters: filter plus bias.
    pub fn parameter_count(&self) -> usize {
        self.filter_len() + self.cout
    }

    /// Fills `rows` (block of output points starting at `start`) with their im2col rows.
    fn im2col(&self, pairs: &ConvPairs, features: &[f32], start: usize, rows: &mut [f32]) {
        simd_level().dispatch(Im2col {
            pairs,
            values: features,
            width: self.cin,
            start,
            rows,
            transposed: false,
        })
    }

    /// Small outputs (cout ≪ cin): transform the inputs first, G = F·K (n_in × 64·cout),
    /// then gather out_i = b + Σ w_k G_j[cell_k]. The same GEMM work as im2col, but the
    /// per-pair work scales with cout instead of cin.
    fn forward_transform_first(
        &self,
        pairs: &ConvPairs,
        filter: &[f32],
        bias: &[f32],
        features: &[f32],
    ) -> Vec<f32> {
        let (cin, cout) = (self.cin, self.cout);
        let width = FILTER_CELLS * cout;
        // k[c, (cell, o)] = filter[(cell, c), o].
        let mut k = vec![0.0f32; cin * width];
        for cell in 0..FILTER_CELLS {
            for c in 0..cin {
                for o in 0..cout {
                    k[c * width + cell * cout + o] = filter[(cell * cin + c) * cout + o];
                }
            }
        }
        let mut g = vec![0.0f32; pairs.n_in * width];
        Rhs::new(self.precision, &k, cin, width).a_b(&mut g, features, pairs.n_in, false);
        let mut out = vec![0.0f32; pairs.n_out * cout];
        out.par_chunks_mut(cout).enumerate().for_each(|(i, row)| {
            row.copy_from_slice(bias);
            for p in pairs.pair_range(i) {
                let j = pairs.sources[p] as usize;
                let t = &pairs.taps[p];
                let gj = &g[j * width..(j + 1) * width];
                for k in 0..8 {
                    let cell = t.cells[k] as usize;
                    let w = t.weights[k];
                    for (o, &v) in row.iter_mut().zip(&gj[cell * cout..(cell + 1) * cout]) {
                        *o += w * v;
                    }
                }
            }
        });
        out
    }

    /// The output (n_out × cout) for input features (n_in × cin).
    pub fn forward(
        &self,
        pairs: &ConvPairs,
        filter: &[f32],
        bias: &[f32],
        features: &[f32],
    ) -> Vec<f32> {
        assert_eq!(filter.len(), self.filter_len());
        assert_eq!(bias.len(), self.cout);
        assert_eq!(features.len(), pairs.n_in * self.cin);
        if 4 * self.cout <= self.cin {
            return self.forward_transform_first(pairs, filter, bias, features);
        }
        let (cout, row_len) = (self.cout, FILTER_CELLS * self.cin);
        let block = block_rows(row_len);
        let filter = Rhs::new(self.precision, filter, row_len, cout);
        let mut out = vec![0.0f32; pairs.n_out * cout];
        out.par_chunks_mut(block * cout)
            .enumerate()
            .for_each(|(b, out_block)| {
                let rows = out_block.len() / cout;
                with_scratch(rows * row_len, |buf| {
                    self.im2col(pairs, features, b * block, buf);
                    for row in out_block.chunks_mut(cout) {
                        row.copy_from_slice(bias);
                    }
                    filter.a_b(out_block, buf, rows, true);
                })
            });
        out
    }

    /// Accumulates ∂L/∂filter and ∂L/∂bias into `grad_filter`, `grad_bias` for the output
    /// gradient `grad_out` (n_out × cout), and returns the input gradients asked for.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        pairs: &ConvPairs,
        filter: &[f32],
        features: &[f32],
        grad_out: &[f32],
        grad_filter: &mut [f32],
        grad_bias: &mut [f32],
        want_features: bool,
        want_positions: bool,
    ) -> ConvInputGradients {
        let (cin, cout) = (self.cin, self.cout);
        assert_eq!(grad_out.len(), pairs.n_out * cout);
        for row in grad_out.chunks(cout) {
            for (g, &d) in grad_bias.iter_mut().zip(row) {
                *g += d;
            }
        }
        let mut result = ConvInputGradients::default();
        // The transposed rows are 64·cout wide against the direct rows' 64·cin, and the
        // feature gradient needs them anyway: then one scatter serves both gradients.
        if want_features || cout < cin {
            result.features = self.transposed_backward(
                pairs,
                filter,
                features,
                grad_out,
                grad_filter,
                want_features,
            );
        } else {
            self.filter_gradient_direct(pairs, features, grad_out, grad_filter);
        }
        if want_positions {
            let (d_out, d_in) = self.position_gradient(pairs, filter, features, grad_out);
            result.out_positions = Some(d_out);
            result.in_positions = Some(d_in);
        }
        result
    }

    /// ∂L/∂filter = Σ_blocks im2col_blockᵀ · grad_out_block, in fixed groups of blocks.
    fn filter_gradient_direct(
        &self,
        pairs: &ConvPairs,
        features: &[f32],
        grad_out: &[f32],
        grad_filter: &mut [f32],
    ) {
        let cout = self.cout;
        let row_len = FILTER_CELLS * self.cin;
        let n_out = pairs.n_out;
        let block = block_rows(row_len);
        let blocks = n_out.div_ceil(block);
        let per_group = blocks.div_ceil(GRADIENT_GROUPS).max(1);
        let partials: Vec<Vec<f32>> = (0..blocks.div_ceil(per_group))
            .into_par_iter()
            .map(|g| {
                let mut acc = vec![0.0f32; self.filter_len()];
                for b in g * per_group..((g + 1) * per_group).min(blocks) {
                    let start = b * block;
                    let rows = block.min(n_out - start);
                    with_scratch(rows * row_len, |buf| {
                        self.im2col(pairs, features, start, buf);
                        let dy = &grad_out[start * cout..(start + rows) * cout];
                        self.at_b(&mut acc, buf, dy, rows, row_len, cout);
                    });
                }
                acc
            })
            .collect();
        add_in_order(grad_filter, &partials);
    }

    /// The transposed convolution: each input point j gathers
    /// T_j[cell, o] = Σ_{i: j ∈ N(i)} w_k · grad_out_i[o] (64·cout values). Then
    /// ∂L/∂f_j = T_j · filterᵀ (channels swapped), and ∂L/∂K[cell, c, o] = Σ_j f_j[c] T_j[cell, o],
    /// the same sum as Σ_i im2col_iᵀ · grad_out_i in another order. Accumulates the filter
    /// gradient; returns ∂L/∂features when `want_features`.
    fn transposed_backward(
        &self,
        pairs: &ConvPairs,
        filter: &[f32],
        features: &[f32],
        grad_out: &[f32],
        grad_filter: &mut [f32],
        want_features: bool,
    ) -> Option<Vec<f32>> {
        let (cin, cout) = (self.cin, self.cout);
        let n_in = pairs.n_in;
        let width = FILTER_CELLS * cout;
        // filter_t[(cell, o), c] = filter[(cell, c), o].
        let mut filter_t = Vec::new();
        if want_features {
            filter_t = vec![0.0f32; self.filter_len()];
            for cell in 0..FILTER_CELLS {
                for c in 0..cin {
                    for o in 0..cout {
                        filter_t[(cell * cout + o) * cin + c] = filter[(cell * cin + c) * cout + o];
                    }
                }
            }
        }
        let filter_t = want_features.then(|| Rhs::new(self.precision, &filter_t, width, cin));
        let block = block_rows(width);
        let blocks = n_in.div_ceil(block);
        let per_group = blocks.div_ceil(GRADIENT_GROUPS).max(1);
        let group_rows = per_group * block;
        let groups = blocks.div_ceil(per_group);
        let mut grad = vec![0.0f32; if want_features { n_in * cin } else { 0 }];
        let mut chunks: Vec<Option<&mut [f32]>> =
            grad.chunks_mut(group_rows * cin).map(Some).collect();
        chunks.resize_with(groups, || None);
        // acc[c, (cell, o)]: the filter gradient with its input channel first.
        let partials: Vec<Vec<f32>> = chunks
            .into_par_iter()
            .enumerate()
            .map(|(g, mut grad_chunk)| {
                let mut acc = vec![0.0f32; cin * width];
                for b in g * per_group..((g + 1) * per_group).min(blocks) {
                    let start = b * block;
                    let rows = block.min(n_in - start);
                    with_scratch(rows * width, |buf| {
                        simd_level().dispatch(Im2col {
                            pairs,
                            values: grad_out,
                            width: cout,
                            start,
                            rows: buf,
                            transposed: true,
                        });
                        if let (Some(chunk), Some(filter_t)) =
                            (grad_chunk.as_deref_mut(), &filter_t)
                        {
                            let local = (start - g * group_rows) * cin;
                            let dst = &mut chunk[local..local + rows * cin];
                            filter_t.a_b(dst, buf, rows, false);
                        }
                        let f = &features[start * cin..(start + rows) * cin];
                        self.at_b(&mut acc, f, buf, rows, cin, width);
                    });
                }
                acc
            })
            .collect();
        if !partials.is_empty() {
            let mut total = vec![0.0f32; cin * width];
            add_in_order(&mut total, &partials);
            // grad_filter[cell, c, o] += total[c, cell, o], one task per filter cell.
            grad_filter
                .par_chunks_mut(cin * cout)
                .enumerate()
                .for_each(|(cell, dst)| {
                    for (c, row) in dst.chunks_mut(cout).enumerate() {
                        let src = &total[c * width + cell * cout..c * width + (cell + 1) * cout];
                        for (d, &v) in row.iter_mut().zip(src) {
                            *d += v;
                        }
                    }
                });
        }
        want_features.then_some(grad)
    }

    /// ∂L/∂x for output and input points. Per pair, ∂L/∂r = Σ_k (f_j · dA_i[cell_k]) ∇w_k(r)
    /// with dA = grad_out · filterᵀ and r = (x_j − x_i)/R.
    fn position_gradient(
        &self,
        pairs: &ConvPairs,
        filter: &[f32],
        features: &[f32],
        grad_out: &[f32],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let (cin, cout) = (self.cin, self.cout);
        let row_len = FILTER_CELLS * cin;
        let n_out = pairs.n_out;
        let block = block_rows(row_len);
        let inv_r = 1.0 / pairs.radius;
        let mut pair_grad = vec![[0.0f32; 3]; pairs.len()];
        let mut d_out = vec![[0.0f32; 3]; n_out];
        // With bf16 products, filterᵀ (cout × 64·cin) packed once.
        let packed = self.bf16().then(|| {
            let mut ft = vec![0.0f32; row_len * cout];
            for (r, row) in filter.chunks(cout).enumerate() {
                for (o, &v) in row.iter().enumerate() {
                    ft[o * row_len + r] = v;
                }
            }
            gemm_bf16::PackedRhs::new(&ft, cout, row_len)
        });
        // Pair gradients split at block boundaries, so each task owns its pairs.
        let jobs: Vec<_> = split_by_offsets(&pairs.offsets, &mut pair_grad, block)
            .into_iter()
            .zip(d_out.chunks_mut(block))
            .enumerate()
            .map(|(b, (g, o))| (b * block, ((b + 1) * block).min(n_out), g, o))
            .collect();
        jobs.into_par_iter().for_each(|(start, end, g, o)| {
            let rows = end - start;
            with_scratch(rows * row_len, |da| {
                let dy = &grad_out[start * cout..end * cout];
                match &packed {
                    Some(ft) => gemm_bf16::a_b(da, dy, ft, rows, false),
                    None => gemm::a_bt(da, dy, filter, rows, cout, row_len, false),
                }
                let base = pairs.offsets[start] as usize;
                for i in start..end {
                    let row = &da[(i - start) * row_len..(i - start + 1) * row_len];
                    let mut acc = [0.0f32; 3];
                    for p in pairs.pair_range(i) {
                        let j = pairs.sources[p] as usize;
                        let f = &features[j * cin..(j + 1) * cin];
                        let (t, grad_w) = taps_with_gradient(pairs.relative[p]);
                        let mut dr = [0.0f32; 3];
                        for (&cell, gw) in t.cells.iter().zip(&grad_w) {
                            let cell = cell as usize;
                            let s: f32 = row[cell * cin..(cell + 1) * cin]
                                .iter()
                                .zip(f)
                                .map(|(a, b)| a * b)
                                .sum();
                            for a in 0..3 {
                                dr[a] += s * gw[a];
                            }
                        }
                        let dx = dr.map(|v| v * inv_r);
                        g[p - base] = dx;
                        for a in 0..3 {
                            acc[a] -= dx[a];
                        }
                    }
                    o[i - start] = acc;
                }
            })
        });
        let d_in: Vec<[f32; 3]> = (0..pairs.n_in)
            .into_par_iter()
            .map(|j| {
                let range =
                    pairs.by_source_offsets[j] as usize..pairs.by_source_offsets[j + 1] as usize;
                let mut acc = [0.0f32; 3];
                for &p in &pairs.by_source[range] {
                    let g = pair_grad[p as usize];
                    for a in 0..3 {
                        acc[a] += g[a];
                    }
                }
                acc
            })
            .collect();
        (d_out, d_in)
    }
}

/// The im2col scatter of a block of rows, as a pulp kernel: compiled for each SIMD level
/// and run at the best one the CPU has (the default target is SSE2 only, and this loop is
/// a large part of a training step). Every level computes the same fused multiply-adds in
/// the same order, so they agree bit for bit.
struct Im2col<'a> {
    pairs: &'a ConvPairs,
    /// Per-point values (`width` each) that the pairs scatter.
    values: &'a [f32],
    width: usize,
    start: usize,
    rows: &'a mut [f32],
    /// Rows are input points gathering from their output points (the transposed
    /// convolution of the feature gradient) instead of output points from inputs.
    transposed: bool,
}

impl pulp::WithSimd for Im2col<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let Im2col {
            pairs,
            values,
            width,
            start,
            rows,
            transposed,
        } = self;
        let row_len = FILTER_CELLS * width;
        rows.fill(0.0);
        for (r, row) in rows.chunks_mut(row_len).enumerate() {
            let point = start + r;
            if transposed {
                let range = pairs.by_source_offsets[point] as usize
                    ..pairs.by_source_offsets[point + 1] as usize;
                for (&i, t) in pairs.by_source_targets[range.clone()]
                    .iter()
                    .zip(&pairs.by_source_taps[range])
                {
                    let i = i as usize;
                    scatter_taps(row, &values[i * width..(i + 1) * width], t);
                }
            } else {
                for p in pairs.offsets[point] as usize..pairs.offsets[point + 1] as usize {
                    let j = pairs.sources[p] as usize;
                    scatter_taps(row, &values[j * width..(j + 1) * width], &pairs.taps[p]);
                }
            }
        }
    }
}

/// Adds `w_k · values` to the `values.len()`-wide segment of each tap's filter cell.
#[inline(always)]
fn scatter_taps(row: &mut [f32], values: &[f32], taps: &Taps) {
    let n = values.len();
    for k in 0..8 {
        let w = taps.weights[k];
        let cell = taps.cells[k] as usize;
        let dst = &mut row[cell * n..(cell + 1) * n];
        for (d, &x) in dst.iter_mut().zip(values) {
            // One vfmadd at V3 and V4 (both imply FMA); correctly rounded fmaf in scalar code.
            *d = w.mul_add(x, *d);
        }
    }
}

/// A dense (fully connected) layer: weight `cin`×`cout` row-major, bias `cout`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dense {
    pub cin: usize,
    pub cout: usize,
}

impl Dense {
    pub fn new(cin: usize, cout: usize) -> Self {
        Dense { cin, cout }
    }

    pub fn parameter_count(&self) -> usize {
        self.cin * self.cout + self.cout
    }

    pub fn forward(&self, weight: &[f32], bias: &[f32], x: &[f32]) -> Vec<f32> {
        let n = x.len() / self.cin;
        let mut out = Vec::with_capacity(n * self.cout);
        for _ in 0..n {
            out.extend_from_slice(bias);
        }
        gemm::a_b(&mut out, x, weight, n, self.cin, self.cout, true);
        out
    }

    /// Accumulates the weight and bias gradients; returns ∂L/∂x.
    pub fn backward(
        &self,
        weight: &[f32],
        x: &[f32],
        grad_out: &[f32],
        grad_weight: &mut [f32],
        grad_bias: &mut [f32],
    ) -> Vec<f32> {
        let n = x.len() / self.cin;
        gemm::at_b(grad_weight, x, grad_out, n, self.cin, self.cout, true);
        for row in grad_out.chunks(self.cout) {
            for (g, &d) in grad_bias.iter_mut().zip(row) {
                *g += d;
            }
        }
        let mut dx = vec![0.0f32; n * self.cin];
        gemm::a_bt(&mut dx, grad_out, weight, n, self.cout, self.cin, false);
        dx
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Every SIMD level this CPU runs, the scalar fallback first (as on a CPU without AVX2).
    fn levels() -> Vec<(&'static str, pulp::Arch)> {
        #[allow(unused_mut)]
        let mut v = vec![("scalar", pulp::Arch::Scalar)];
        // pulp's x86 levels exist only on x86 targets.
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        {
            if let Some(s) = pulp::x86::V3::try_new() {
                v.push(("v3", pulp::Arch::V3(s)));
            }
            if let Some(s) = pulp::x86::V4::try_new() {
                v.push(("v4", pulp::Arch::V4(s)));
            }
        }
        v
    }

    #[test]
    fn im2col_levels_agree_bit_for_bit_and_with_the_explicit_sum() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let pts: Vec<[f32; 3]> = (0..300)
            .map(|_| std::array::from_fn(|_| rng.random_range(0.0..1.0f32)))
            .collect();
        let ins: Vec<[f32; 3]> = (0..250)
            .map(|_| std::array::from_fn(|_| rng.random_range(0.0..1.0f32)))
            .collect();
        let pairs = ConvPairs::search(&pts, &ins, 0.25, false);
        assert!(pairs.len() > 2000, "{} pairs", pairs.len());
        // Widths below, at and above a 512-bit vector, with remainders.
        for width in [3usize, 16, 37] {
            for transposed in [false, true] {
                let (rows_n, values_n) = if transposed {
                    (pairs.n_in, pairs.n_out)
                } else {
                    (pairs.n_out, pairs.n_in)
                };
                let values: Vec<f32> = (0..values_n * width)
                    .map(|_| rng.random_range(-1.0..1.0f32))
                    .collect();
                let row_len = FILTER_CELLS * width;
                // The explicit sum, pair by pair, in f64.
                let mut want = vec![0.0f64; rows_n * row_len];
                for i in 0..pairs.n_out {
                    for p in pairs.pair_range(i) {
                        let j = pairs.sources[p] as usize;
                        let (row, src) = if transposed { (j, i) } else { (i, j) };
                        let t = &pairs.taps[p];
                        for k in 0..8 {
                            for c in 0..width {
                                want[row * row_len + t.cells[k] as usize * width + c] +=
                                    t.weights[k] as f64 * values[src * width + c] as f64;
                            }
                        }
                    }
                }
                let mut first: Option<Vec<f32>> = None;
                for (name, arch) in levels() {
                    // Two blocks, the second starting mid-way, with stale contents.
                    let mut got = vec![f32::NAN; rows_n * row_len];
                    let split = rows_n / 3;
                    let (a, b) = got.split_at_mut(split * row_len);
                    for (start, rows) in [(0, a), (split, b)] {
                        arch.dispatch(Im2col {
                            pairs: &pairs,
                            values: &values,
                            width,
                            start,
                            rows,
                            transposed,
                        });
                    }
                    for (g, w) in got.iter().zip(&want) {
                        assert!(
                            (*g as f64 - w).abs() < 1e-5 * (1.0 + w.abs()),
                            "{name} width {width} transposed {transposed}: {g} vs {w}"
                        );
                    }
                    match &first {
                        None => first = Some(got),
                        Some(f) => assert!(
                            f.iter().zip(&got).all(|(x, y)| x.to_bits() == y.to_bits()),
                            "{name} differs from scalar (width {width}, transposed {transposed})"
                        ),
                    }
                }
            }
        }
    }
}

//! Matrix products with bfloat16 inputs and f32 accumulation, for training's large
//! convolutions (the im2col product and its two gradients).
//!
//! Every input is rounded to bfloat16 (8-bit significand, round to nearest even); the
//! products of two bfloat16 values are exact in f32 and are summed in f32. This is the
//! mixed precision that GPU training uses (bf16 operands, f32 accumulators and master
//! weights).
//!
//! Written by hand because no maintained crate has it: faer's and `gemm`'s kernels are f32
//! FMA only, and gemmkit 0.1's bf16 product writes bf16 outputs (a layer's filter
//! gradient is summed over thousands of blocks and must stay f32). On CPUs with
//! AVX512-BF16 (Zen 4 and 5, Sapphire Rapids and later) `vdpbf16ps` multiplies 32 bf16
//! pairs per instruction against `vfmadd`'s 16 f32: 1.9× the flops of one core of the
//! development machine (321 against 171 GFLOP/s in a register-only loop). Elsewhere the
//! same rounding is emulated (inputs rounded, then faer's f32 product), so training means
//! the same thing on every CPU; the two differ only in the order of the f32 sums.

use crate::gemm;

/// Rounds to the nearest bfloat16 (ties to even), as `vcvtne2ps2bf16` does; subnormal
/// inputs become zero, as that instruction flushes them, and NaN stays NaN.
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x0040) as u16;
    }
    if b & 0x7f80_0000 == 0 {
        return ((b >> 16) & 0x8000) as u16;
    }
    // Adding 0x7fff plus the kept lowest bit rounds to nearest, ties to even; a carry
    // into the exponent is the correct rounding up (to infinity past the largest value).
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The f32 value of a bfloat16.
pub fn bf16_value(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x` rounded to bfloat16, as an f32.
pub fn round_bf16(x: f32) -> f32 {
    bf16_value(bf16_bits(x))
}

/// Whether this CPU runs the `vdpbf16ps` kernels (std caches the answer).
pub fn has_native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // BW for the 16-bit permutes of the packing (every AVX512-BF16 CPU has it).
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the `vdpbf16ps` kernels take a product with n output columns: the CPU has
/// them and n is a whole number of 16-lane vectors.
fn kernel_takes(n: usize) -> bool {
    has_native_bf16() && n.is_multiple_of(16)
}

/// The right-hand side B (k×n) of `C = A · B`, rounded to bf16 once and laid out for
/// whichever product will use it.
pub struct PackedRhs {
    k: usize,
    n: usize,
    layout: Layout,
}

enum Layout {
    /// For the kernels: the pairs (B[2p, j], B[2p + 1, j]) side by side, row pair by row
    /// pair (`vdpbf16ps` sums adjacent pairs).
    Pairs(Vec<u16>),
    /// For the emulation: B rounded, row-major.
    Rounded(Vec<f32>),
}

impl PackedRhs {
    /// Packs B given row-major (k×n).
    pub fn new(b: &[f32], k: usize, n: usize) -> PackedRhs {
        Self::with_native(b, k, n, true)
    }

    /// As [`PackedRhs::new`], for the emulation when `native` is false.
    fn with_native(b: &[f32], k: usize, n: usize, native: bool) -> PackedRhs {
        let b = &b[..k * n];
        let layout = match native && kernel_takes(n) {
            #[cfg(target_arch = "x86_64")]
            true => {
                let mut pairs = Vec::new();
                // SAFETY: `kernel_takes`: AVX512F, BW and BF16, and n a multiple of 16;
                // b is k×n.
                unsafe { native::pack_row_pairs(b, k, n, &mut pairs) };
                Layout::Pairs(pairs)
            }
            _ => Layout::Rounded(b.iter().map(|&x| round_bf16(x)).collect()),
        };
        PackedRhs { k, n, layout }
    }
}

/// C (m×n) = [C +] bf16(A) (m×k) · B, A row-major f32.
pub fn a_b(c: &mut [f32], a: &[f32], b: &PackedRhs, m: usize, add: bool) {
    let (k, n) = (b.k, b.n);
    assert!(a.len() >= m * k && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    match &b.layout {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Pairs` is made only when `kernel_takes(n)`; the slices hold m×k, the
        // packed k×n and m×n values (asserted).
        Layout::Pairs(pairs) => unsafe { native::a_b(c, a, pairs, m, k, n, add) },
        #[cfg(not(target_arch = "x86_64"))]
        Layout::Pairs(_) => unreachable!("no kernels on this architecture"),
        Layout::Rounded(rounded) => {
            let ra: Vec<f32> = a[..m * k].iter().map(|&x| round_bf16(x)).collect();
            gemm::a_b(c, &ra, rounded, m, k, n, add);
        }
    }
}

/// C (k×n) = [C +] bf16(A)ᵀ · bf16(B) with A (m×k) and B (m×n) row-major: a sum over
/// the m rows, as a weight gradient.
pub fn at_b(c: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize, add: bool) {
    assert!(a.len() >= m * k && b.len() >= m * n && c.len() >= k * n);
    if k == 0 || n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if kernel_takes(n) {
        // SAFETY: the CPU has AVX512F, BW and BF16, n is a multiple of 16, and the
        // slices hold m×k, m×n and k×n values (asserted).
        unsafe { native::at_b(c, a, b, m, k, n, add) };
        return;
    }
    let ra: Vec<f32> = a[..m * k].iter().map(|&x| round_bf16(x)).collect();
    let rb: Vec<f32> = b[..m * n].iter().map(|&x| round_bf16(x)).collect();
    gemm::at_b(c, &ra, &rb, m, k, n, add);
}

#[cfg(target_arch = "x86_64")]
mod native {
    //! The AVX512-BF16 kernels. A tile of MR rows × 16·NV columns of C stays in
    //! registers (MR·NV ≤ 24 accumulators) while the pairs of the reduction stream by:
    //! each pair costs NV vector loads of B, MR broadcasts of A and MR·NV `vdpbf16ps`.
    use std::arch::x86_64::*;
    use std::cell::RefCell;

    /// Reduction pairs per pass: a B panel of 128 pairs × 96 columns is 48 KiB.
    const KC_PAIRS: usize = 128;
    /// Rows converted together (a multiple of every tile height below).
    const ROW_GROUP: usize = 12;

    thread_local! {
        static LHS: RefCell<Vec<u32>> = const { RefCell::new(Vec::new()) };
        static RHS: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
    }

    /// Where tiles read and write: `pairs` reduction pairs; A's pairs (u32) at a + i·lda + p
    /// for C's row i; B's at b + 2·(p·ldb + j) (u16) for column j; C at c + i·ldc + j.
    #[derive(Clone, Copy)]
    struct Operands {
        pairs: usize,
        a: *const u32,
        lda: usize,
        b: *const u16,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        /// Add to C instead of overwriting it.
        add: bool,
    }

    impl Operands {
        /// The same operands from C's row i and column j on.
        ///
        /// # Safety
        /// The offsets stay inside the three buffers.
        unsafe fn from(self, i: usize, j: usize) -> Operands {
            Operands {
                a: self.a.add(i * self.lda),
                b: self.b.add(2 * j),
                c: self.c.add(i * self.ldc + j),
                ..self
            }
        }
    }

    /// One MR × 16·NV tile: C[i][16v..16v+16] (+)= Σ_p A[i, pair p] · B[pair p, cols].
    ///
    /// # Safety
    /// AVX512F, BW and BF16; for i < MR and p < pairs, A readable at i·lda + p, B at
    /// 2·(p·ldb) + 32·NV, C writable at i·ldc + 16·NV.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn tile<const MR: usize, const NV: usize>(o: Operands) {
        let Operands {
            pairs,
            a,
            lda,
            b,
            ldb,
            c,
            ldc,
            add,
        } = o;
        let mut acc = [[_mm512_setzero_ps(); NV]; MR];
        for p in 0..pairs {
            let mut bv = [_mm512_setzero_si512(); NV];
            for (v, x) in bv.iter_mut().enumerate() {
                *x = _mm512_loadu_si512(b.add(2 * p * ldb + 32 * v) as *const __m512i);
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_epi32(*a.add(i * lda + p) as i32);
                for (r, y) in row.iter_mut().zip(&bv) {
                    // SAFETY: both are 512-bit vectors; the bit patterns are bf16 pairs.
                    *r = _mm512_dpbf16_ps(
                        *r,
                        std::mem::transmute::<__m512i, __m512bh>(x),
                        std::mem::transmute::<__m512i, __m512bh>(*y),
                    );
                }
            }
        }
        for (i, row) in acc.iter().enumerate() {
            for (v, r) in row.iter().enumerate() {
                let dst = c.add(i * ldc + 16 * v);
                let out = if add {
                    _mm512_add_ps(_mm512_loadu_ps(dst), *r)
                } else {
                    *r
                };
                _mm512_storeu_ps(dst, out);
            }
        }
    }

    /// The tile of `mr` (1..=6) rows and `nv` (1, 2, 4 or 6) vectors.
    ///
    /// # Safety
    /// As [`tile`], with MR = mr and NV = nv.
    #[inline(always)]
    unsafe fn tile_dyn(mr: usize, nv: usize, o: Operands) {
        macro_rules! go {
            ($($m:literal)*; $nv:literal) => {
                match mr {
                    $($m => tile::<$m, $nv>(o),)*
                    _ => unreachable!("tile height {mr}"),
                }
            };
        }
        match nv {
            1 => go!(1 2 3 4 5 6; 1),
            2 => go!(1 2 3 4 5 6; 2),
            4 => go!(1 2 3 4 5 6; 4),
            6 => go!(1 2 3 4; 6),
            _ => unreachable!("tile width {nv}"),
        }
    }

    /// The column passes of an n-wide product (n a multiple of 16): (first column,
    /// vectors, tile height), widest first: 96 columns in tiles of 4 rows, 64 and 32 in
    /// tiles of 6.
    fn column_passes(n: usize) -> Vec<(usize, usize, usize)> {
        let mut passes = Vec::new();
        let mut j = 0;
        while j < n {
            let left = (n - j) / 16;
            let (nv, mr) = match left {
                6.. if left != 8 => (6, 4),
                4.. => (4, 6),
                2 | 3 => (2, 6),
                _ => (1, 6),
            };
            passes.push((j, nv, mr));
            j += 16 * nv;
        }
        passes
    }

    /// Runs the tiles of C's rows `0..rows` for every column pass.
    ///
    /// # Safety
    /// As [`tile`] for each tile.
    #[inline(always)]
    unsafe fn row_group(rows: usize, passes: &[(usize, usize, usize)], o: Operands) {
        for &(j, nv, mr) in passes {
            let mut i = 0;
            while i < rows {
                let h = mr.min(rows - i);
                tile_dyn(h, nv, o.from(i, j));
                i += h;
            }
        }
    }

    /// Rounds 16 f32 to bf16 (`vcvtneps2bf16`).
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    #[inline]
    unsafe fn convert16(src: *const f32) -> __m256i {
        // SAFETY: 256-bit bf16 vector to 256-bit integer vector, same bits.
        std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(_mm512_loadu_ps(src)))
    }

    /// Rounds `src` (rows×n, row-major) to bf16 pairs of rows: `dst[2·(p·n + j) + t]` =
    /// src[2p + t, j] (a zero row pads an odd count), the layout the tiles read B in.
    ///
    /// # Safety
    /// AVX512F, BW and BF16; n a multiple of 16; `src` holds rows×n values.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub unsafe fn pack_row_pairs(src: &[f32], rows: usize, n: usize, dst: &mut Vec<u16>) {
        assert!(src.len() >= rows * n && n.is_multiple_of(16));
        let pairs = rows.div_ceil(2);
        dst.resize(pairs * 2 * n, 0);
        // Interleaves row halves: [x0..x15 | y0..y15] → [x0 y0 x1 y1 …].
        let interleave = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20,
            4, 19, 3, 18, 2, 17, 1, 16, 0,
        );
        let zeros = [0.0f32; 16];
        for p in 0..pairs {
            let even = src.as_ptr().add(2 * p * n);
            let odd = (2 * p + 1 < rows).then(|| src.as_ptr().add((2 * p + 1) * n));
            let out = dst.as_mut_ptr().add(2 * p * n);
            for j in (0..n).step_by(16) {
                let x = _mm512_loadu_ps(even.add(j));
                let y = _mm512_loadu_ps(odd.map_or(zeros.as_ptr(), |o| o.add(j)));
                // SAFETY: 512-bit bf16 vector to 512-bit integer vector, same bits.
                let both = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(y, x));
                _mm512_storeu_si512(
                    out.add(2 * j) as *mut __m512i,
                    _mm512_permutexvar_epi16(interleave, both),
                );
            }
        }
    }

    /// C (m×n) = [C +] bf16(A) · B with B packed by `PackedRhs`.
    ///
    /// # Safety
    /// AVX512F, BW and BF16; n a multiple of 16; `a` m×k, `b` ⌈k/2⌉·2n, `c` m×n.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub unsafe fn a_b(
        c: &mut [f32],
        a: &[f32],
        b: &[u16],
        m: usize,
        k: usize,
        n: usize,
        add: bool,
    ) {
        let kp = k.div_ceil(2);
        let passes = column_passes(n);
        LHS.with(|buf| {
            let mut buf = buf.borrow_mut();
            buf.resize(ROW_GROUP * KC_PAIRS, 0);
            let abuf = buf.as_mut_ptr();
            let mut p0 = 0;
            while p0 < kp {
                let pairs = KC_PAIRS.min(kp - p0);
                let (k0, k1) = (2 * p0, (2 * (p0 + pairs)).min(k));
                let mut i0 = 0;
                while i0 < m {
                    let rows = ROW_GROUP.min(m - i0);
                    // This group's A rows for this pass, as bf16 pairs.
                    for r in 0..rows {
                        let src = a.as_ptr().add((i0 + r) * k);
                        let dst = abuf.add(r * KC_PAIRS) as *mut u16;
                        let mut kk = k0;
                        while kk + 16 <= k1 {
                            _mm256_storeu_si256(
                                dst.add(kk - k0) as *mut __m256i,
                                convert16(src.add(kk)),
                            );
                            kk += 16;
                        }
                        while kk < k1 {
                            *dst.add(kk - k0) = super::bf16_bits(*src.add(kk));
                            kk += 1;
                        }
                        if (k1 - k0) % 2 == 1 {
                            *dst.add(k1 - k0) = 0;
                        }
                    }
                    let o = Operands {
                        pairs,
                        a: abuf,
                        lda: KC_PAIRS,
                        b: b.as_ptr().add(2 * p0 * n),
                        ldb: n,
                        c: c.as_mut_ptr().add(i0 * n),
                        ldc: n,
                        add: add || p0 > 0,
                    };
                    row_group(rows, &passes, o);
                    i0 += rows;
                }
                p0 += pairs;
            }
        });
    }

    /// C (k×n) = [C +] bf16(A)ᵀ · bf16(B), A (m×k), B (m×n): the m rows are the reduction.
    ///
    /// # Safety
    /// AVX512F, BW and BF16; n a multiple of 16; `a` m×k, `b` m×n, `c` k×n.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub unsafe fn at_b(
        c: &mut [f32],
        a: &[f32],
        b: &[f32],
        m: usize,
        k: usize,
        n: usize,
        add: bool,
    ) {
        let (a, b) = (&a[..m * k], &b[..m * n]);
        let mp = m.div_ceil(2);
        let passes = column_passes(n);
        LHS.with(|abuf| {
            RHS.with(|bbuf| {
                let (mut abuf, mut bbuf) = (abuf.borrow_mut(), bbuf.borrow_mut());
                // Aᵀ as pairs: abuf[kk·mp + p] = (A[2p, kk], A[2p + 1, kk]).
                abuf.resize(k * mp, 0);
                for p in 0..mp {
                    let even = &a[2 * p * k..(2 * p + 1) * k];
                    let odd = a.get((2 * p + 1) * k..(2 * p + 2) * k);
                    for kk in 0..k {
                        let lo = super::bf16_bits(even[kk]) as u32;
                        let hi = odd.map_or(0, |o| super::bf16_bits(o[kk]) as u32);
                        abuf[kk * mp + p] = lo | (hi << 16);
                    }
                }
                pack_row_pairs(b, m, n, &mut bbuf);
                // C's k rows against the mp row pairs of the reduction.
                let o = Operands {
                    pairs: mp,
                    a: abuf.as_ptr(),
                    lda: mp,
                    b: bbuf.as_ptr(),
                    ldb: n,
                    c: c.as_mut_ptr(),
                    ldc: n,
                    add,
                };
                row_group(k, &passes, o);
            })
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 3.0
            })
            .collect()
    }

    /// The obvious product of bf16-rounded inputs, in f64: (value, Σ|terms|) per entry.
    fn reference(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<(f64, f64)> {
        let mut c = vec![(0.0, 0.0); m * n];
        for i in 0..m {
            for j in 0..n {
                for l in 0..k {
                    let t = round_bf16(a[i * k + l]) as f64 * round_bf16(b[l * n + j]) as f64;
                    c[i * n + j].0 += t;
                    c[i * n + j].1 += t.abs();
                }
            }
        }
        c
    }

    fn transpose(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
        let mut t = vec![0.0; a.len()];
        for i in 0..rows {
            for j in 0..cols {
                t[j * rows + i] = a[i * cols + j];
            }
        }
        t
    }

    /// Within f32 summation error of the reference: |c − ref| ≤ 4·k·2⁻²⁴·Σ|terms|.
    fn assert_close(c: &[f32], r: &[(f64, f64)], k: usize, what: &str) {
        for (idx, (&x, &(v, s))) in c.iter().zip(r).enumerate() {
            let tol = 4.0 * k as f64 * f32::EPSILON as f64 / 2.0 * s + 1e-30;
            assert!(
                (x as f64 - v).abs() <= tol,
                "{what}: entry {idx}: {x} against {v} (tolerance {tol})"
            );
        }
    }

    #[test]
    fn rounding_is_to_nearest_even() {
        // 1 + 2⁻⁸ is halfway between 1 and 1 + 2⁻⁷: ties to the even 1.
        assert_eq!(round_bf16(1.0 + 1.0 / 256.0), 1.0);
        // 1 + 3·2⁻⁸ is halfway between 1 + 2⁻⁷ and 1 + 2⁻⁶: ties to the even 1 + 2⁻⁶.
        assert_eq!(round_bf16(1.0 + 3.0 / 256.0), 1.0 + 1.0 / 64.0);
        assert_eq!(round_bf16(1.0 + 1.0 / 256.0 + 1e-6), 1.0 + 1.0 / 128.0);
        assert_eq!(round_bf16(-2.5), -2.5);
        assert_eq!(round_bf16(f32::MAX), f32::INFINITY);
        assert!(round_bf16(f32::NAN).is_nan());
        assert_eq!(round_bf16(1e-40), 0.0);
        // Every bf16 value is its own rounding.
        for h in (0u16..0x7f80).step_by(37) {
            let x = bf16_value(h);
            if x == 0.0 || x.is_normal() {
                assert_eq!(bf16_bits(x), h);
            }
        }
    }

    /// The hardware's rounding (`vcvtne2ps2bf16`, in the packing) is the emulation's, on
    /// ties, subnormals, overflow, infinities and NaN.
    #[test]
    fn the_kernels_round_as_the_emulation_does() {
        if !has_native_bf16() {
            return;
        }
        let special = [
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            -(1.0 + 3.0 / 256.0),
            1e-40,
            -1e-40,
            f32::MIN_POSITIVE,
            f32::MAX,
            -f32::MAX,
            f32::INFINITY,
            f32::NAN,
            3.0e38,
            0.1,
            -0.0,
        ];
        let mut b = values(32, 9);
        b[..special.len()].copy_from_slice(&special);
        let Layout::Pairs(pairs) = PackedRhs::new(&b, 2, 16).layout else {
            panic!("the kernels' layout on a CPU that has them");
        };
        for j in 0..16 {
            for t in 0..2 {
                let (got, want) = (pairs[2 * j + t], bf16_bits(b[t * 16 + j]));
                assert_eq!(
                    got,
                    want,
                    "{} rounded to {got:#06x}, not {want:#06x}",
                    b[t * 16 + j]
                );
            }
        }
    }

    #[test]
    fn products_match_the_rounded_reference() {
        // Widths that take every column pass (16 … 160), odd k and m, and several passes
        // over k (KC_PAIRS = 128 pairs).
        for &(m, k, n) in &[
            (13, 34, 64),
            (7, 301, 96),
            (25, 7, 32),
            (3, 520, 16),
            (19, 64, 160),
            (1, 2, 48),
        ] {
            let a = values(m * k, m as u64 * 31 + k as u64);
            let b = values(k * n, n as u64 * 7 + 3);
            let r = reference(&a, &b, m, k, n);
            for native in [false, has_native_bf16()] {
                let packed = PackedRhs::with_native(&b, k, n, native);
                let mut c = vec![0.5f32; m * n];
                a_b(&mut c, &a, &packed, m, false);
                assert_close(&c, &r, k, &format!("a_b {m}×{k}×{n} native {native}"));
                // add = true adds the same product again.
                a_b(&mut c, &a, &packed, m, true);
                let twice: Vec<(f64, f64)> = r.iter().map(|&(v, s)| (2.0 * v, 2.0 * s)).collect();
                assert_close(&c, &twice, k, "a_b add");
            }
            // at_b: C (k×n) = Aᵀ·B with A stored (m×k): here A = aᵀ stored (k×m).
            let at = transpose(&a, m, k);
            let mut c = vec![0.0f32; m * n];
            at_b(&mut c, &at, &b, k, m, n, false);
            assert_close(&c, &r, k, &format!("at_b {k}×{m}×{n}"));
            let mut c2 = vec![1.0f32; m * n];
            at_b(&mut c2, &at, &b, k, m, n, true);
            let plus: Vec<(f64, f64)> = r.iter().map(|&(v, s)| (v + 1.0, s + 1.0)).collect();
            assert_close(&c2, &plus, k, "at_b add");
        }
    }

    #[test]
    fn widths_off_the_kernel_fall_back_to_the_same_rounding() {
        let (m, k, n) = (5, 40, 3);
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let r = reference(&a, &b, m, k, n);
        let mut c = vec![0.0f32; m * n];
        a_b(&mut c, &a, &PackedRhs::new(&b, k, n), m, false);
        assert_close(&c, &r, k, "a_b n = 3");
        let mut c = vec![0.0f32; m * n];
        at_b(&mut c, &transpose(&a, m, k), &b, k, m, n, false);
        assert_close(&c, &r, k, "at_b n = 3");
    }
}

/// Not a test: the one-core rates of faer and of these kernels on the shapes of training,
/// quoted in `bench/results_train_speed.md` (`RAYON_NUM_THREADS=1 cargo test --release -p
/// rivulet-cconv gemm_rates -- --ignored --nocapture`). Ignored, so it never runs by default.
#[cfg(test)]
mod gemm_rates {
    use super::*;

    /// Prints the GFLOP/s of `faer` and `bf16` (each run `reps` times) for an m×k×n product.
    fn compare(
        what: &str,
        (m, k, n): (usize, usize, usize),
        mut faer: impl FnMut(),
        mut bf16: impl FnMut(),
    ) {
        let reps = 200;
        let rate = |f: &mut dyn FnMut()| {
            let t = std::time::Instant::now();
            for _ in 0..reps {
                f();
            }
            2.0 * (m * k * n * reps) as f64 / t.elapsed().as_secs_f64() / 1e9
        };
        let (f, g) = (rate(&mut faer), rate(&mut bf16));
        println!(
            "{what} {m}x{k}x{n}: faer {f:.1} GF/s bf16 {g:.1} GF/s ratio {:.2}",
            g / f
        );
    }

    #[test]
    #[ignore]
    fn print_gemm_rates() {
        let fill =
            |len: usize, q: usize| -> Vec<f32> { (0..len).map(|i| (i % q) as f32 * 0.1).collect() };
        for shape @ (m, k, n) in [(96, 6144, 64), (96, 4096, 64), (96, 4096, 96)] {
            let (a, b) = (fill(m * k, 17), fill(k * n, 13));
            let p = PackedRhs::new(&b, k, n);
            let mut c = vec![0.0f32; m * n];
            let mut c2 = c.clone();
            compare(
                "a_b",
                shape,
                || gemm::a_b(&mut c, &a, &b, m, k, n, true),
                || a_b(&mut c2, &a, &p, m, true),
            );
        }
        for shape @ (m, k, n) in [(96, 96, 4096), (96, 64, 4096), (96, 320, 32)] {
            let (a, b) = (fill(m * k, 17), fill(m * n, 13));
            let mut c = vec![0.0f32; k * n];
            let mut c2 = c.clone();
            compare(
                "at_b",
                shape,
                || gemm::at_b(&mut c, &a, &b, m, k, n, true),
                || at_b(&mut c2, &a, &b, m, k, n, true),
            );
        }
    }
}

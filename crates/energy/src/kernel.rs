//! The PBF kernels of Müller et al. 2003, as Position Based Fluids (Macklin & Müller 2013)
//! uses them: poly6 for the density (eq. 6) and the spiky gradient for the Jacobi
//! constraint gradients (eq. 7–9). `h` is the support radius.
//!
//! Hand-written (a few lines each) because no maintained crate ships SPH kernels in glam
//! types; `rivulet-sph` has the cubic spline only, which [`DensityKernelFn`] wraps as the
//! alternative density estimator.
//!
//! The solve's inner loops evaluate [`LANES`] pairs at a time (`w_lanes`, `grad_lanes`):
//! the same arithmetic per pair as the scalar forms, branch-free so that it vectorises, and
//! summed by the callers in list order, so the solve's results keep their bits.

use glam::Vec3;
use rivulet_sph::kernel::CubicSpline;

use crate::DensityKernel;

/// The density kernel W of a solve, as [`DensityKernel`] chooses it.
#[derive(Clone, Copy, Debug)]
pub enum DensityKernelFn {
    Poly6(Poly6),
    CubicSpline(CubicSpline),
}

impl DensityKernelFn {
    pub fn new(kind: DensityKernel, h: f32) -> Self {
        match kind {
            DensityKernel::Poly6 => Self::Poly6(Poly6::new(h)),
            DensityKernel::CubicSpline => Self::CubicSpline(CubicSpline::new(h)),
        }
    }

    /// W at squared distance `r2`.
    #[inline]
    pub fn w(&self, r2: f32) -> f32 {
        match self {
            Self::Poly6(k) => k.w(r2),
            // The neighbour lists reach h + skin: the pairs beyond h need no square root.
            Self::CubicSpline(k) => {
                let h = k.support_radius();
                if r2 >= h * h {
                    0.0
                } else {
                    k.w(r2.sqrt())
                }
            }
        }
    }

    /// The exact ∇W with respect to the first point, at offset `x = x_i − x_j`.
    #[inline]
    pub fn grad(&self, x: Vec3) -> Vec3 {
        match self {
            Self::Poly6(k) => k.grad(x),
            Self::CubicSpline(k) => k.grad_w(x),
        }
    }
    /// [`Self::w`] of every lane of `r2` into `out`, with the same arithmetic per lane (so
    /// the same bits), both branches computed and one selected: the loop has no branch per
    /// pair and vectorises, where the scalar form mispredicts on neighbours that straddle
    /// the spline's knots at random.
    #[inline]
    pub fn w_lanes(&self, r2: &[f32; LANES], out: &mut [f32; LANES]) {
        match self {
            Self::Poly6(k) => {
                for (o, &r2) in out.iter_mut().zip(r2) {
                    let d = k.h2 - r2;
                    let v = k.k * d * d * d;
                    *o = if r2 >= k.h2 { 0.0 } else { v };
                }
            }
            Self::CubicSpline(k) => {
                let (h, inv_h, c) = (k.support_radius(), k.inv_support_radius(), k.w_zero());
                let h2 = h * h;
                for (o, &r2) in out.iter_mut().zip(r2) {
                    let q = r2.sqrt() * inv_h;
                    let q2 = q * q;
                    let inner = c * (6.0 * q2 * q - 6.0 * q2 + 1.0);
                    let f = 1.0 - q;
                    let outer = c * 2.0 * f * f * f;
                    let v = if q <= 0.5 { inner } else { outer };
                    *o = if r2 >= h2 || q > 1.0 { 0.0 } else { v };
                }
            }
        }
    }
}

/// Pairs evaluated together by the batched kernels ([`DensityKernelFn::w_lanes`]).
pub const LANES: usize = 16;

/// The offsets x_i − x_j of up to [`LANES`] pairs, component by component, with their
/// squared lengths (lanes past the pairs loaded hold earlier values; they are computed
/// and ignored).
#[derive(Clone, Copy, Debug, Default)]
pub struct PairLanes {
    pub offsets: [Vec3; LANES],
    pub r2: [f32; LANES],
}

impl PairLanes {
    /// Loads the offsets `pi − q` of `others` (at most [`LANES`]).
    #[inline]
    pub fn load(&mut self, pi: Vec3, others: impl Iterator<Item = Vec3>) {
        for ((o, r2), q) in self.offsets.iter_mut().zip(&mut self.r2).zip(others) {
            *o = pi - q;
            *r2 = o.length_squared();
        }
    }
}

/// The poly6 kernel `W(x) = 315/(64π h⁹)·(h² − |x|²)³` for |x| < h, 0 beyond.
#[derive(Clone, Copy, Debug)]
pub struct Poly6 {
    h2: f32,
    k: f32,
}

impl Poly6 {
    pub fn new(h: f32) -> Self {
        let k = 315.0 / (64.0 * std::f64::consts::PI * (h as f64).powi(9));
        Self {
            h2: h * h,
            k: k as f32,
        }
    }

    /// W at squared distance `r2`.
    #[inline]
    pub fn w(&self, r2: f32) -> f32 {
        if r2 >= self.h2 {
            0.0
        } else {
            let d = self.h2 - r2;
            self.k * d * d * d
        }
    }

    /// The exact gradient ∇W with respect to the first point, at offset `x = x_i − x_j`:
    /// `−6·k·(h² − |x|²)²·x`. It vanishes at |x| = 0, which is why PBF uses the spiky
    /// gradient in its Jacobi step instead.
    #[inline]
    pub fn grad(&self, x: Vec3) -> Vec3 {
        let r2 = x.length_squared();
        if r2 >= self.h2 {
            Vec3::ZERO
        } else {
            let d = self.h2 - r2;
            x * (-6.0 * self.k * d * d)
        }
    }
}

/// The gradient of the spiky kernel `W(x) = 15/(π h⁶)·(h − |x|)³`:
/// `∇W = −45/(π h⁶)·(h − |x|)²·x/|x|`, nonzero as |x| → 0 (no clustering of particles
/// in the PBF Jacobi step, Macklin & Müller 2013 §3). It is not the gradient of poly6.
#[derive(Clone, Copy, Debug)]
pub struct SpikyGrad {
    h: f32,
    k: f32,
}

impl SpikyGrad {
    pub fn new(h: f32) -> Self {
        let k = 45.0 / (std::f64::consts::PI * (h as f64).powi(6));
        Self { h, k: k as f32 }
    }

    /// [`Self::grad`] of every lane, with the same arithmetic per lane (the same bits),
    /// without a branch per pair (see [`DensityKernelFn::w_lanes`]).
    #[inline]
    pub fn grad_lanes(&self, pairs: &PairLanes, out: &mut [Vec3; LANES]) {
        // Per lane: the factor of x and whether the scalar form returns it (not ZERO).
        let mut factor = [0.0f32; LANES];
        let mut inside = [false; LANES];
        for ((f, a), &r2) in factor.iter_mut().zip(&mut inside).zip(&pairs.r2) {
            let r = r2.sqrt();
            let d = self.h - r;
            *f = -self.k * d * d / r;
            *a = r2 < self.h * self.h && r > 1e-9 * self.h;
        }
        for (((o, x), &f), &a) in out.iter_mut().zip(&pairs.offsets).zip(&factor).zip(&inside) {
            *o = if a { *x * f } else { Vec3::ZERO };
        }
    }

    /// ∇W at offset `x = x_i − x_j`; zero beyond the support and at |x| = 0 (no direction).
    #[inline]
    pub fn grad(&self, x: Vec3) -> Vec3 {
        let r2 = x.length_squared();
        // Beyond h (a third of the pairs in lists of radius h + skin): no square root.
        if r2 >= self.h * self.h {
            return Vec3::ZERO;
        }
        let r = r2.sqrt();
        if r <= 1e-9 * self.h {
            Vec3::ZERO
        } else {
            let d = self.h - r;
            x * (-self.k * d * d / r)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poly6_integrates_to_one_and_its_gradient_matches_finite_differences() {
        let h = 0.1f32;
        let w = Poly6::new(h);
        let n = 100;
        let dx = 2.0 * h as f64 / n as f64;
        let mut sum = 0.0f64;
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    let c = |a: usize| -h as f64 + (a as f64 + 0.5) * dx;
                    sum += w.w((c(i).powi(2) + c(j).powi(2) + c(k).powi(2)) as f32) as f64;
                }
            }
        }
        assert!(
            (sum * dx.powi(3) - 1.0).abs() < 2e-3,
            "∫W = {}",
            sum * dx.powi(3)
        );
        let e = 1e-4f32;
        for x in [Vec3::new(0.01, 0.02, -0.015), Vec3::new(0.04, -0.03, 0.05)] {
            let f = |y: Vec3| w.w(y.length_squared()) as f64;
            let fd = Vec3::new(
                ((f(x + Vec3::X * e) - f(x - Vec3::X * e)) / (2.0 * e as f64)) as f32,
                ((f(x + Vec3::Y * e) - f(x - Vec3::Y * e)) / (2.0 * e as f64)) as f32,
                ((f(x + Vec3::Z * e) - f(x - Vec3::Z * e)) / (2.0 * e as f64)) as f32,
            );
            let g = w.grad(x);
            assert!((g - fd).length() < 1e-2 * g.length(), "{g} vs {fd}");
        }
        assert_eq!(w.w(h * h), 0.0);
        assert_eq!(w.grad(Vec3::new(h, 0.0, 0.0)), Vec3::ZERO);
    }

    #[test]
    fn the_batched_kernels_have_the_bits_of_the_pair_by_pair_ones() {
        let h = 0.1f32;
        // Offsets across the support: zero, tiny, the knot q = ½, just inside and outside h,
        // beyond h + skin.
        let mut offsets = vec![
            Vec3::ZERO,
            Vec3::new(1e-12, 0.0, 0.0),
            Vec3::new(0.5 * h, 0.0, 0.0),
            Vec3::new(0.0, h * (1.0 - f32::EPSILON), 0.0),
            Vec3::new(0.0, 0.0, h),
            Vec3::new(0.0, 0.0, h * 1.0001),
            Vec3::new(0.07, -0.05, 0.04),
        ];
        for k in 0..100 {
            let t = k as f32 * 0.37;
            offsets
                .push(Vec3::new(t.sin(), (1.3 * t).cos(), (0.7 * t).sin()) * (0.0012 * k as f32));
        }
        let spiky = SpikyGrad::new(h);
        let kernels = [
            DensityKernelFn::new(DensityKernel::Poly6, h),
            DensityKernelFn::new(DensityKernel::CubicSpline, h),
        ];
        let mut pairs = PairLanes::default();
        for chunk in offsets.chunks(LANES) {
            pairs.load(Vec3::ZERO, chunk.iter().map(|x| -*x));
            let mut g = [Vec3::ZERO; LANES];
            spiky.grad_lanes(&pairs, &mut g);
            for (x, g) in chunk.iter().zip(&g) {
                let want = spiky.grad(*x);
                assert_eq!(
                    g.to_array().map(f32::to_bits),
                    want.to_array().map(f32::to_bits),
                    "{x}"
                );
            }
            for w in &kernels {
                let mut v = [0.0f32; LANES];
                w.w_lanes(&pairs.r2, &mut v);
                for (x, v) in chunk.iter().zip(&v) {
                    assert_eq!(
                        v.to_bits(),
                        w.w(x.length_squared()).to_bits(),
                        "{w:?} at {x}"
                    );
                }
            }
        }
    }

    #[test]
    fn spiky_gradient_is_the_derivative_of_the_spiky_kernel() {
        let h = 0.1f32;
        let g = SpikyGrad::new(h);
        let spiky =
            |r: f64| 15.0 / (std::f64::consts::PI * (h as f64).powi(6)) * (h as f64 - r).powi(3);
        for r in [0.01f64, 0.05, 0.09] {
            let e = 1e-6;
            let dwdr = (spiky(r + e) - spiky(r - e)) / (2.0 * e);
            let a = g.grad(Vec3::new(0.0, r as f32, 0.0));
            assert!(
                (a.y as f64 - dwdr).abs() < 1e-3 * dwdr.abs(),
                "{} vs {dwdr}",
                a.y
            );
        }
        assert_eq!(g.grad(Vec3::ZERO), Vec3::ZERO);
        assert_eq!(g.grad(Vec3::new(0.0, 0.2, 0.0)), Vec3::ZERO);
    }
}

//! The cubic spline kernel (Monaghan 1992) in 3D, as SPlisHSPlasH's `CubicKernel`.
//!
//! `W(r, h) = k·(6q³ − 6q² + 1)` for q = r/h ≤ ½, `k·2(1 − q)³` for ½ < q ≤ 1, 0 beyond,
//! with k = 8/(π h³), so that ∫W dV = 1. h is the support radius (4r in rivulet).

use glam::Vec3;

#[derive(Clone, Copy, Debug)]
pub struct CubicSpline {
    h: f32,
    inv_h: f32,
    k: f32,
    l: f32,
}

impl CubicSpline {
    pub fn new(support_radius: f32) -> Self {
        let h = support_radius;
        let pi = std::f32::consts::PI;
        Self {
            h,
            inv_h: 1.0 / h,
            k: 8.0 / (pi * h * h * h),
            l: 48.0 / (pi * h * h * h),
        }
    }

    pub fn support_radius(&self) -> f32 {
        self.h
    }

    /// 1/h, as [`Self::w`] scales distances by it.
    pub fn inv_support_radius(&self) -> f32 {
        self.inv_h
    }

    /// W at distance `r`.
    #[inline]
    pub fn w(&self, r: f32) -> f32 {
        let q = r * self.inv_h;
        if q <= 0.5 {
            let q2 = q * q;
            self.k * (6.0 * q2 * q - 6.0 * q2 + 1.0)
        } else if q <= 1.0 {
            let f = 1.0 - q;
            self.k * 2.0 * f * f * f
        } else {
            0.0
        }
    }

    /// W at zero distance.
    #[inline]
    pub fn w_zero(&self) -> f32 {
        self.k
    }

    /// ∇W with respect to the first point, at offset `x = x_i − x_j`.
    #[inline]
    pub fn grad_w(&self, x: Vec3) -> Vec3 {
        let r2 = x.length_squared();
        if r2 <= 1e-18 || r2 > self.h * self.h {
            return Vec3::ZERO;
        }
        let r = r2.sqrt();
        let q = r * self.inv_h;
        let grad_q = x * (self.inv_h / r);
        if q <= 0.5 {
            grad_q * (self.l * q * (3.0 * q - 2.0))
        } else {
            let f = 1.0 - q;
            grad_q * (-self.l * f * f)
        }
    }

    /// W and ∇W together at offset `x = x_i − x_j` (one square root). Both branches of the
    /// spline are evaluated and one is selected, so the compiler can avoid an
    /// unpredictable branch per pair (neighbours straddle q = ½ at random).
    #[inline]
    pub fn w_and_grad(&self, x: Vec3) -> (f32, Vec3) {
        let r2 = x.length_squared();
        let r = r2.sqrt();
        let q = (r * self.inv_h).min(1.0);
        let f = 1.0 - q;
        let inner = q <= 0.5;
        let w = if inner {
            self.k * (6.0 * q * q * q - 6.0 * q * q + 1.0)
        } else {
            self.k * 2.0 * f * f * f
        };
        let dwdr = if inner {
            self.l * q * (3.0 * q - 2.0) * self.inv_h
        } else {
            -self.l * f * f * self.inv_h
        };
        // r = 0 (a particle with itself) has no gradient; beyond h everything is 0.
        let scale = if r2 > 1e-18 { dwdr / r } else { 0.0 };
        (w, x * scale)
    }

    /// dW/dr at distance `r` (negative inside the support).
    #[inline]
    pub fn dw_dr(&self, r: f32) -> f32 {
        let q = r * self.inv_h;
        if q <= 0.5 {
            self.l * q * (3.0 * q - 2.0) * self.inv_h
        } else if q <= 1.0 {
            let f = 1.0 - q;
            -self.l * f * f * self.inv_h
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integrates_to_one() {
        // Midpoint rule on a fine grid over the support cube.
        let h = 0.1f32;
        let kernel = CubicSpline::new(h);
        let n = 120;
        let dx = 2.0 * h as f64 / n as f64;
        let mut sum = 0.0f64;
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    let p = |a: usize| -h as f64 + (a as f64 + 0.5) * dx;
                    let r = (p(i).powi(2) + p(j).powi(2) + p(k).powi(2)).sqrt();
                    sum += kernel.w(r as f32) as f64;
                }
            }
        }
        let integral = sum * dx * dx * dx;
        assert!((integral - 1.0).abs() < 1e-3, "∫W = {integral}");
    }

    #[test]
    fn lattice_at_half_support_sums_to_one() {
        // With spacing h/2 (2r for h = 4r), the lattice sum Σ W·(2r)³ is 1 to 1e-4: a
        // block sampled at 2r starts at rest density.
        let h = 0.1f32;
        let kernel = CubicSpline::new(h);
        let s = h / 2.0;
        let mut sum = 0.0f64;
        for i in -3i32..=3 {
            for j in -3i32..=3 {
                for k in -3i32..=3 {
                    let r = s * ((i * i + j * j + k * k) as f32).sqrt();
                    sum += kernel.w(r) as f64;
                }
            }
        }
        assert!((sum * (s as f64).powi(3) - 1.0).abs() < 1e-4, "{sum}");
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let kernel = CubicSpline::new(0.1);
        let eps = 1e-4f32;
        for &x in &[
            Vec3::new(0.01, 0.02, -0.015),
            Vec3::new(0.04, -0.03, 0.02),
            Vec3::new(-0.07, 0.01, 0.05),
            Vec3::new(0.0, 0.049, 0.0),
            Vec3::new(0.0, 0.051, 0.0),
        ] {
            let g = kernel.grad_w(x);
            let fd = Vec3::new(
                kernel.w((x + Vec3::X * eps).length()) - kernel.w((x - Vec3::X * eps).length()),
                kernel.w((x + Vec3::Y * eps).length()) - kernel.w((x - Vec3::Y * eps).length()),
                kernel.w((x + Vec3::Z * eps).length()) - kernel.w((x - Vec3::Z * eps).length()),
            ) / (2.0 * eps);
            assert!(
                (g - fd).length() <= 1e-2 * fd.length().max(1.0),
                "x {x}: analytic {g}, finite difference {fd}"
            );
            let (w, g2) = kernel.w_and_grad(x);
            assert!(
                (w - kernel.w(x.length())).abs() < 1e-3
                    && (g2 - g).length() < 1e-3 * g.length().max(1.0)
            );
            let dwdr = kernel.dw_dr(x.length());
            assert!((g.length() - dwdr.abs()).abs() <= 1e-3 * dwdr.abs().max(1.0));
        }
        assert_eq!(kernel.grad_w(Vec3::new(0.2, 0.0, 0.0)), Vec3::ZERO);
        assert_eq!(kernel.w(0.1), 0.0);
        assert!((kernel.w(0.0) - kernel.w_zero()).abs() < 1e-6);
    }
}

//! Filter coordinates of a neighbour: the volume-preserving ball-to-cube map, the poly6
//! window and the trilinear taps of the 4×4×4 filter grid, as Open3D's
//! `ComputeFilterCoordinates` with `BALL_TO_CUBE_VOLUME_PRESERVING`, `LINEAR` interpolation
//! and `align_corners` (the setting DeepLagrangianFluids uses).
//!
//! The map is written once, generic over [`Scalar`], so that the same code gives values
//! (`f32`) and exact Jacobians ([`Dual3`], forward-mode derivatives with respect to the
//! three components of the relative position) for the position gradients.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// Filter grid size per axis.
pub const FILTER_SIZE: usize = 4;
/// Filter cells (4×4×4).
pub const FILTER_CELLS: usize = FILTER_SIZE * FILTER_SIZE * FILTER_SIZE;

/// The arithmetic the map needs.
pub trait Scalar:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    fn value(self) -> f32;
    fn constant(v: f32) -> Self;
    fn sqrt(self) -> Self;
    fn atan(self) -> Self;
    fn abs(self) -> Self {
        if self.value() < 0.0 {
            -self
        } else {
            self
        }
    }
    /// |self| with the sign of `sign` (as C's copysign).
    fn copysign(self, sign: f32) -> Self {
        let a = self.abs();
        if sign.is_sign_negative() {
            -a
        } else {
            a
        }
    }
    fn scale(self, k: f32) -> Self {
        self * Self::constant(k)
    }
}

impl Scalar for f32 {
    fn value(self) -> f32 {
        self
    }
    fn constant(v: f32) -> Self {
        v
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn atan(self) -> Self {
        f32::atan(self)
    }
}

/// A value with its gradient with respect to three inputs (forward-mode AD).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dual3 {
    pub v: f32,
    pub d: [f32; 3],
}

impl Dual3 {
    /// Input variable `axis` with value `v`.
    pub fn variable(v: f32, axis: usize) -> Self {
        let mut d = [0.0; 3];
        d[axis] = 1.0;
        Dual3 { v, d }
    }
    fn chain(self, v: f32, dv: f32) -> Self {
        Dual3 {
            v,
            d: self.d.map(|x| x * dv),
        }
    }
}

impl Add for Dual3 {
    type Output = Dual3;
    fn add(self, o: Dual3) -> Dual3 {
        Dual3 {
            v: self.v + o.v,
            d: [self.d[0] + o.d[0], self.d[1] + o.d[1], self.d[2] + o.d[2]],
        }
    }
}
impl Sub for Dual3 {
    type Output = Dual3;
    fn sub(self, o: Dual3) -> Dual3 {
        Dual3 {
            v: self.v - o.v,
            d: [self.d[0] - o.d[0], self.d[1] - o.d[1], self.d[2] - o.d[2]],
        }
    }
}
// The product rule's `+` is intended.
#[allow(clippy::suspicious_arithmetic_impl)]
impl Mul for Dual3 {
    type Output = Dual3;
    fn mul(self, o: Dual3) -> Dual3 {
        Dual3 {
            v: self.v * o.v,
            d: std::array::from_fn(|k| self.d[k] * o.v + self.v * o.d[k]),
        }
    }
}
#[allow(clippy::suspicious_arithmetic_impl)]
impl Div for Dual3 {
    type Output = Dual3;
    fn div(self, o: Dual3) -> Dual3 {
        let inv = 1.0 / o.v;
        Dual3 {
            v: self.v * inv,
            d: std::array::from_fn(|k| (self.d[k] - self.v * inv * o.d[k]) * inv),
        }
    }
}
impl Neg for Dual3 {
    type Output = Dual3;
    fn neg(self) -> Dual3 {
        Dual3 {
            v: -self.v,
            d: self.d.map(|x| -x),
        }
    }
}
impl Scalar for Dual3 {
    fn value(self) -> f32 {
        self.v
    }
    fn constant(v: f32) -> Self {
        Dual3 { v, d: [0.0; 3] }
    }
    fn sqrt(self) -> Self {
        let s = self.v.sqrt();
        self.chain(s, if s > 0.0 { 0.5 / s } else { 0.0 })
    }
    fn atan(self) -> Self {
        self.chain(self.v.atan(), 1.0 / (1.0 + self.v * self.v))
    }
}

/// Maps the unit ball to the cylinder of radius 1 and height [−1, 1] around z, preserving
/// volume (as Open3D's `MapSphereToCylinder`).
fn sphere_to_cylinder<T: Scalar>(x: T, y: T, z: T) -> [T; 3] {
    let sq_norm = x * x + y * y + z * z;
    if sq_norm.value() < 1e-12 {
        let zero = T::constant(0.0);
        return [zero, zero, zero];
    }
    let norm = sq_norm.sqrt();
    let sq_xy = x * x + y * y;
    if 1.25 * z.value() * z.value() > sq_xy.value() {
        let s = (norm.scale(3.0) / (norm + z.abs())).sqrt();
        [x * s, y * s, norm.copysign(z.value())]
    } else {
        let s = norm / sq_xy.sqrt();
        [x * s, y * s, z.scale(1.5)]
    }
}

/// Maps the cylinder to the cube [−1, 1]³ (as Open3D's `MapCylinderToCube`).
fn cylinder_to_cube<T: Scalar>([x, y, z]: [T; 3]) -> [T; 3] {
    let sq_xy = x * x + y * y;
    if sq_xy.value() < 1e-12 {
        let zero = T::constant(0.0);
        return [zero, zero, z];
    }
    let norm_xy = sq_xy.sqrt();
    let four_over_pi = 4.0 / std::f32::consts::PI;
    if y.value().abs() <= x.value().abs() {
        let t = norm_xy.copysign(x.value());
        [t, (t * (y / x).atan()).scale(four_over_pi), z]
    } else {
        let t = norm_xy.copysign(y.value());
        [(t * (x / y).atan()).scale(four_over_pi), t, z]
    }
}

/// The volume-preserving ball-to-cube map of a point of the unit ball into [−1, 1]³.
pub fn ball_to_cube<T: Scalar>(r: [T; 3]) -> [T; 3] {
    cylinder_to_cube(sphere_to_cylinder(r[0], r[1], r[2]))
}

/// The poly6 window of DeepLagrangianFluids, clamp((1 − |r|²)³, 0, 1), for r in units of
/// the conv radius.
pub fn poly6<T: Scalar>(r: [T; 3]) -> T {
    let q = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
    if q.value() >= 1.0 {
        return T::constant(0.0);
    }
    let t = T::constant(1.0) - q;
    t * t * t
}

/// The eight trilinear taps of one neighbour: filter cell indices (z·16 + y·4 + x, as
/// Open3D) and weights with the window folded in.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Taps {
    pub cells: [u8; 8],
    pub weights: [f32; 8],
}

fn grid_corner(c: f32) -> (usize, usize, f32) {
    let max = (FILTER_SIZE - 1) as f32;
    let i0 = (c.max(0.0) as usize).min(FILTER_SIZE - 1);
    let i1 = (i0 + 1).min(FILTER_SIZE - 1);
    let a = (c.min(max) - i0 as f32).clamp(0.0, 1.0);
    (i0, i1, a)
}

/// Generic tap computation: returns cell indices and weights of type `T`.
fn taps_generic<T: Scalar>(r: [T; 3]) -> ([u8; 8], [T; 8]) {
    let window = poly6(r);
    let u = ball_to_cube(r);
    // align_corners: [−1, 1] → [0, 3].
    let half_span = 0.5 * (FILTER_SIZE - 1) as f32;
    let c = u.map(|v| (v + T::constant(1.0)).scale(half_span));
    let (x0, x1, _) = grid_corner(c[0].value());
    let (y0, y1, _) = grid_corner(c[1].value());
    let (z0, z1, _) = grid_corner(c[2].value());
    // Fractions as T so that their derivatives carry; clamped ones are constants.
    let frac = |cv: T, i0: usize| -> T {
        let a = cv.value() - i0 as f32;
        if (0.0..=1.0).contains(&a) {
            cv - T::constant(i0 as f32)
        } else {
            T::constant(a.clamp(0.0, 1.0))
        }
    };
    let a = frac(c[0], x0);
    let b = frac(c[1], y0);
    let cz = frac(c[2], z0);
    let one = T::constant(1.0);
    let (na, nb, nc) = (one - a, one - b, one - cz);
    let idx = |z: usize, y: usize, x: usize| (z * 16 + y * 4 + x) as u8;
    let cells = [
        idx(z0, y0, x0),
        idx(z0, y0, x1),
        idx(z0, y1, x0),
        idx(z0, y1, x1),
        idx(z1, y0, x0),
        idx(z1, y0, x1),
        idx(z1, y1, x0),
        idx(z1, y1, x1),
    ];
    let w = [
        na * nb * nc,
        a * nb * nc,
        na * b * nc,
        a * b * nc,
        na * nb * cz,
        a * nb * cz,
        na * b * cz,
        a * b * cz,
    ];
    (cells, w.map(|t| t * window))
}

/// The taps of a neighbour at relative position `r = (x_j − x_i) / R`.
pub fn taps(r: [f32; 3]) -> Taps {
    let (cells, weights) = taps_generic(r);
    Taps { cells, weights }
}

/// The taps and the gradients of their weights with respect to `r`.
pub fn taps_with_gradient(r: [f32; 3]) -> (Taps, [[f32; 3]; 8]) {
    let rd = [
        Dual3::variable(r[0], 0),
        Dual3::variable(r[1], 1),
        Dual3::variable(r[2], 2),
    ];
    let (cells, w) = taps_generic(rd);
    (
        Taps {
            cells,
            weights: w.map(|d| d.v),
        },
        w.map(|d| d.d),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ball_maps_into_cube_and_preserves_volume() {
        // Monte Carlo: uniform points in the ball map to uniform points in the cube, so
        // each octant-like sub-box of the cube receives its volume share.
        let mut state = 12345u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0
        };
        let mut counts = [0usize; 8];
        let mut n = 0;
        while n < 200_000 {
            let p = [next(), next(), next()];
            if p[0] * p[0] + p[1] * p[1] + p[2] * p[2] >= 1.0 {
                continue;
            }
            n += 1;
            let u = ball_to_cube(p);
            assert!(u.iter().all(|v| v.abs() <= 1.0 + 1e-5), "{u:?}");
            // Bin by |u| < 0.5 on each axis: each of the 8 classes has volume 1/8.
            let k = (u[0].abs() < 0.5) as usize
                | ((u[1].abs() < 0.5) as usize) << 1
                | ((u[2].abs() < 0.5) as usize) << 2;
            counts[k] += 1;
        }
        for c in counts {
            let share = c as f64 / n as f64;
            assert!((share - 0.125).abs() < 0.006, "{counts:?}");
        }
    }

    #[test]
    fn trilinear_weights_sum_to_window() {
        for r in [
            [0.1, -0.3, 0.5],
            [0.0, 0.0, 0.0],
            [0.7, 0.7, 0.0],
            [-0.2, 0.9, 0.1],
        ] {
            let t = taps(r);
            let sum: f32 = t.weights.iter().sum();
            assert!((sum - poly6(r)).abs() < 1e-6);
        }
    }

    #[test]
    fn tap_gradients_match_finite_differences() {
        let h = 1e-3f32;
        for r in [
            [0.1f32, -0.3, 0.5],
            [0.37, 0.21, -0.44],
            [-0.6, 0.1, 0.2],
            [0.05, 0.6, -0.3],
        ] {
            let (t, g) = taps_with_gradient(r);
            for axis in 0..3 {
                let mut rp = r;
                let mut rm = r;
                rp[axis] += h;
                rm[axis] -= h;
                let (tp, tm) = (taps(rp), taps(rm));
                assert_eq!(tp.cells, t.cells, "stay inside one cell");
                assert_eq!(tm.cells, t.cells);
                for (k, gk) in g.iter().enumerate() {
                    let fd = (tp.weights[k] - tm.weights[k]) / (2.0 * h);
                    assert!(
                        (fd - gk[axis]).abs() < 2e-2 * (1.0 + fd.abs()),
                        "r {r:?} axis {axis} tap {k}: fd {fd} ad {}",
                        gk[axis]
                    );
                }
            }
        }
    }
}

/// A set of particles: positions and optional per-particle attributes.
///
/// Positions are in metres, velocities in m/s, density in kg/m³, viscosity as the
/// scene gives it (kinematic, m²/s). Attributes, when present, have one entry per
/// particle; [`ParticleSet::validate`] checks that.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ParticleSet {
    pub positions: Vec<[f32; 3]>,
    pub velocities: Option<Vec<[f32; 3]>>,
    pub density: Option<Vec<f32>>,
    pub viscosity: Option<Vec<f32>>,
}

impl ParticleSet {
    pub fn from_positions(positions: Vec<[f32; 3]>) -> Self {
        Self {
            positions,
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Checks attribute lengths and that every value is finite.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.positions.len();
        let check3 = |name: &str, v: &[[f32; 3]]| -> Result<(), String> {
            if v.len() != n {
                return Err(format!("{name} has {} entries for {n} particles", v.len()));
            }
            if let Some(i) = v.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
                return Err(format!("{name} of particle {i} is not finite"));
            }
            Ok(())
        };
        let check1 = |name: &str, v: &[f32]| -> Result<(), String> {
            if v.len() != n {
                return Err(format!("{name} has {} entries for {n} particles", v.len()));
            }
            if let Some(i) = v.iter().position(|c| !c.is_finite()) {
                return Err(format!("{name} of particle {i} is not finite"));
            }
            Ok(())
        };
        check3("position", &self.positions)?;
        if let Some(v) = &self.velocities {
            check3("velocity", v)?;
        }
        if let Some(v) = &self.density {
            check1("density", v)?;
        }
        if let Some(v) = &self.viscosity {
            check1("viscosity", v)?;
        }
        Ok(())
    }

    /// Calls `put` with particle `i`'s optional attributes in the order the per-point
    /// record formats (PLY, BGEO) lay them out: velocity (3), density, viscosity; each only
    /// when present.
    pub fn point_attributes(&self, i: usize, mut put: impl FnMut(f32)) {
        if let Some(v) = &self.velocities {
            v[i].iter().for_each(|&c| put(c));
        }
        if let Some(d) = &self.density {
            put(d[i]);
        }
        if let Some(m) = &self.viscosity {
            put(m[i]);
        }
    }

    /// Reorders the particles so that particle `k` of the result is particle `order[k]`.
    pub fn permuted(&self, order: &[usize]) -> Self {
        let pick3 = |v: &Vec<[f32; 3]>| order.iter().map(|&i| v[i]).collect::<Vec<_>>();
        let pick1 = |v: &Vec<f32>| order.iter().map(|&i| v[i]).collect::<Vec<_>>();
        Self {
            positions: pick3(&self.positions),
            velocities: self.velocities.as_ref().map(pick3),
            density: self.density.as_ref().map(pick1),
            viscosity: self.viscosity.as_ref().map(pick1),
        }
    }
}

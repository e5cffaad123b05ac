//! Property tests: random particle sets survive every writer/reader pair bit for bit.

use proptest::prelude::*;
use rivulet_particles::formats::{bgeo, ply, vtk_legacy, vtu};
use rivulet_particles::{read_particles, ParticleSet};

fn finite() -> impl Strategy<Value = f32> {
    use proptest::num::f32 as f;
    f::POSITIVE | f::NEGATIVE | f::NORMAL | f::SUBNORMAL | f::ZERO
}

fn vec3() -> impl Strategy<Value = [f32; 3]> {
    [finite(), finite(), finite()]
}

prop_compose! {
    fn particle_set()(n in 0usize..60)(
        positions in prop::collection::vec(vec3(), n),
        velocities in prop::option::of(prop::collection::vec(vec3(), n)),
        density in prop::option::of(prop::collection::vec(finite(), n)),
        viscosity in prop::option::of(prop::collection::vec(finite(), n)),
    ) -> ParticleSet {
        ParticleSet { positions, velocities, density, viscosity }
    }
}

/// Compares bit patterns, so that -0.0 vs 0.0 or a changed subnormal would be caught.
fn bits(set: &ParticleSet) -> Vec<u32> {
    let mut out: Vec<u32> = set
        .positions
        .iter()
        .flatten()
        .map(|v| v.to_bits())
        .collect();
    out.push(u32::MAX); // separators keep the parts apart
    if let Some(v) = &set.velocities {
        out.extend(v.iter().flatten().map(|v| v.to_bits()));
    }
    out.push(u32::MAX - 1);
    if let Some(v) = &set.density {
        out.extend(v.iter().map(|v| v.to_bits()));
    }
    out.push(u32::MAX - 2);
    if let Some(v) = &set.viscosity {
        out.extend(v.iter().map(|v| v.to_bits()));
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn ply_round_trip(set in particle_set()) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("p.ply");
        ply::write(&p, &set).unwrap();
        let back = read_particles(&p).unwrap();
        prop_assert_eq!(&back, &set);
        prop_assert_eq!(bits(&back), bits(&set));
    }

    #[test]
    fn bgeo_round_trip(set in particle_set(), gzip in any::<bool>()) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join(if gzip { "p.bgeo.gz" } else { "p.bgeo" });
        bgeo::write(&p, &set, gzip).unwrap();
        let back = read_particles(&p).unwrap();
        prop_assert_eq!(&back, &set);
        prop_assert_eq!(bits(&back), bits(&set));
    }

    #[test]
    fn vtu_and_vtk_round_trip(set in particle_set()) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("p.vtu");
        vtu::write(&p, &set).unwrap();
        prop_assert_eq!(bits(&read_particles(&p).unwrap()), bits(&set));
        let p = d.path().join("p.vtk");
        vtk_legacy::write(&p, &set).unwrap();
        prop_assert_eq!(bits(&read_particles(&p).unwrap()), bits(&set));
    }

    #[test]
    fn bgeo_sorts_any_permutation_by_id(set in particle_set(), seed in any::<u64>()) {
        // Write, then shuffle the point records on disk (id included), as SPlisHSPlasH
        // reorders particles; reading must restore id order.
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("p.bgeo");
        bgeo::write(&p, &set, false).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let n = set.len();
        let words = 4 + 3 * set.velocities.is_some() as usize
            + set.density.is_some() as usize + set.viscosity.is_some() as usize + 1;
        let start = bytes.len() - 2 - n * words * 4;
        let mut order: Vec<usize> = (0..n).collect();
        let mut s = seed | 1;
        for i in (1..n).rev() {
            s ^= s << 13; s ^= s >> 7; s ^= s << 17;
            order.swap(i, (s % (i as u64 + 1)) as usize);
        }
        let mut shuffled = bytes[..start].to_vec();
        for &i in &order {
            let r = start + i * words * 4;
            shuffled.extend_from_slice(&bytes[r..r + words * 4]);
        }
        shuffled.extend_from_slice(&[0x00, 0xff]);
        std::fs::write(&p, &shuffled).unwrap();
        prop_assert_eq!(bits(&read_particles(&p).unwrap()), bits(&set));
    }
}

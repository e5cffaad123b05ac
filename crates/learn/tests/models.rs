//! Models by name, energy models from their own configuration (and their bad input), the
//! report of solves that do not converge, and `rivulet compare` against `evaluate`.

use std::path::Path;

use rivulet_cconv::data::{load_split, Split};
use rivulet_cconv::model::{self, ModelInfo};
use rivulet_learn::compare::{run_compare, CompareJob};
use rivulet_learn::eval::evaluate;
use rivulet_learn::models::{
    self, energy_default_solver, energy_model_info, untrained_energy_default, LearnedPredictor,
    DEFAULT_CCONV, DEFAULT_ENERGY, DEFAULT_WINNER, UNTRAINED_NOTE,
};
use rivulet_learn::train::trained_prediction_loss_weight;
use rivulet_learn::{Constrained, DensityKernel, Inertial, JacobiGradient, SolverConfig};

fn fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../cconv/tests/fixtures/dlf/flat")
}

#[test]
fn shipped_models_load_by_name_as_their_method() {
    let c = models::load(DEFAULT_CCONV).unwrap();
    assert!(matches!(c.predictor, LearnedPredictor::CConv(_)));
    assert!(c.solver().is_none());
    let e = models::load(DEFAULT_ENERGY).unwrap();
    assert_eq!(e.solver(), Some(&energy_default_solver()));
    assert_eq!(e.info.method, "energy");
    // Trained end to end: its own network, not the CConv model's (an untrained energy
    // model, marked by the note, is the CConv network with the solve after it).
    if e.info.notes.contains_key(UNTRAINED_NOTE) {
        assert_eq!(c.net().params, e.net().params);
    } else {
        assert_ne!(c.net().params, e.net().params);
        assert_eq!(trained_prediction_loss_weight(&e.info), 1.0);
    }
    let d = models::load("default").unwrap();
    assert_eq!(d.solver(), models::load(DEFAULT_WINNER).unwrap().solver());
    assert_eq!(d.spec, "default");
}

#[test]
fn the_untrained_energy_model_is_the_cconv_network_with_the_default_solve() {
    // What `--example energy_default` writes for the knob ablations: the shipped CConv
    // network unchanged, the default solver configuration, and the note saying so.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("untrained.safetensors");
    std::fs::write(&path, untrained_energy_default().unwrap()).unwrap();
    let u = models::load(path.to_str().unwrap()).unwrap();
    assert!(matches!(u.predictor, LearnedPredictor::Energy(_)));
    assert!(u.info.notes.contains_key(UNTRAINED_NOTE));
    assert_eq!(u.solver(), Some(&energy_default_solver()));
    let c = models::load(DEFAULT_CCONV).unwrap();
    assert_eq!(u.net().params, c.net().params);
    assert_eq!(u.info.iterations, c.info.iterations);
}

#[test]
fn an_energy_model_steps_as_the_constraint_solve_of_its_own_configuration() {
    let dir = tempfile::tempdir().unwrap();
    let base = model::load("default").unwrap();
    let config = SolverConfig {
        method: rivulet_learn::Method::Global,
        max_iterations: 3,
        ..Default::default()
    };
    let info = energy_model_info(&base.info, &config).unwrap();
    let path = dir.path().join("e.safetensors");
    model::save(&path, &base.net, &info, &[]).unwrap();
    let m = models::load(path.to_str().unwrap()).unwrap();
    assert_eq!(m.solver(), Some(&config));
    let scenes = load_split(&fixtures(), Split::Validation).unwrap();
    let by_hand = Constrained::new(&base.net, config).unwrap();
    let a = evaluate(&m, &scenes.records, 5, |_| {}).unwrap();
    let b = evaluate(&by_hand, &scenes.records, 5, |_| {}).unwrap();
    assert_eq!(
        (
            a.err_n1,
            a.err_n2,
            a.whole_seq,
            a.mse_t,
            a.solve_iterations_per_step
        ),
        (
            b.err_n1,
            b.err_n2,
            b.whole_seq,
            b.mse_t,
            b.solve_iterations_per_step
        )
    );
    assert!(a.solves > 0 && a.solves == a.rollout_steps);
}

/// Saves the shipped network with metadata `info` and returns the load error.
fn load_error(dir: &Path, info: &ModelInfo) -> String {
    let base = model::load("default").unwrap();
    let path = dir.join("bad.safetensors");
    model::save(&path, &base.net, info, &[]).unwrap();
    match models::load(path.to_str().unwrap()) {
        Ok(_) => panic!("loaded {info:?}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_missing_or_bad_solver_configuration_names_the_file_and_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let base = model::load("default").unwrap().info;
    let energy = |solver: serde_json::Value| ModelInfo {
        method: "energy".into(),
        solver: Some(solver),
        ..base.clone()
    };
    let cases = [
        (
            ModelInfo {
                method: "energy".into(),
                ..base.clone()
            },
            "no `solver`",
        ),
        (
            energy(serde_json::json!({"max_iteration": 5})),
            "max_iteration",
        ),
        (
            energy(serde_json::json!({"kernel_radius": 1.0})),
            "kernel_radius",
        ),
        (energy(serde_json::json!({"epsilon": -1.0})), "epsilon"),
        (energy(serde_json::json!({"method": "newton"})), "newton"),
        (energy(serde_json::json!([1, 2])), "solver config"),
        (
            // A configuration for another particle radius than the network's.
            energy(
                serde_json::json!({"particle_radius": 0.05, "kernel_radius": 0.2,
                "boundary_distance": 0.05, "boundary_search": 0.1, "max_step": 0.05}),
            ),
            "particle radius",
        ),
        (
            ModelInfo {
                method: "pbf".into(),
                ..base.clone()
            },
            "unknown method \"pbf\"",
        ),
        (
            ModelInfo {
                solver: Some(serde_json::json!({})),
                ..base.clone()
            },
            "method is \"cconv\"",
        ),
    ];
    for (info, what) in cases {
        let e = load_error(dir.path(), &info);
        assert!(
            e.contains("bad.safetensors") && e.contains(what),
            "{what}: {e}"
        );
    }
    // Fields left out take the defaults, but the density kernel and the per-particle
    // stopping bound: a model file without them was written when poly6 and the absolute
    // c_threshold were the only ones.
    let path = dir.path().join("partial.safetensors");
    let net = model::load("default").unwrap().net;
    model::save(
        &path,
        &net,
        &energy(serde_json::json!({"max_iterations": 7})),
        &[],
    )
    .unwrap();
    let m = models::load(path.to_str().unwrap()).unwrap();
    assert_eq!(
        m.solver(),
        Some(&SolverConfig {
            max_iterations: 7,
            density_kernel: DensityKernel::Poly6,
            c_threshold_per_particle: 0.0,
            ..Default::default()
        })
    );
    // So the committed end-to-end model of that time reads as what it was trained with.
    let dir = env!("CARGO_MANIFEST_DIR");
    let old = models::load(&format!("{dir}/../../models/energy_next.safetensors")).unwrap();
    let c = old.solver().unwrap();
    assert_eq!(
        (
            c.density_kernel,
            c.jacobi_gradient,
            c.c_threshold_per_particle
        ),
        (DensityKernel::Poly6, JacobiGradient::Spiky, 0.0)
    );
    assert_ne!(SolverConfig::default().c_threshold_per_particle, 0.0);
    let e = models::load("no-such-model").err().unwrap().to_string();
    assert!(e.contains("no-such-model"), "{e}");
}

#[test]
fn solves_that_do_not_converge_are_counted_and_give_finite_states() {
    // c_threshold 0 cannot be reached (c < 0 never holds) and one iteration is too few:
    // every solve stops at N_max and takes its best iterate.
    let scenes = load_split(&fixtures(), Split::Validation).unwrap();
    let config = SolverConfig {
        c_threshold: 0.0,
        max_iterations: 1,
        ..Default::default()
    };
    let arch = model::load("default").unwrap().net.architecture;
    let c = Constrained::new(Inertial(arch.clone()), config).unwrap();
    let r = evaluate(&c, &scenes.records, 5, |_| {}).unwrap();
    assert!(r.solves > 0);
    assert_eq!(r.unconverged_solves, r.solves);
    assert_eq!(r.solve_iterations_per_step, 1.0);
    assert_eq!(r.diverged_scenes, 0);
    assert!(r.err_n1.is_finite() && r.whole_seq.is_finite() && r.mse_t.is_finite());
    // The default configuration converges on the same scenes.
    let ok = Constrained::new(Inertial(arch), SolverConfig::default()).unwrap();
    let r = evaluate(&ok, &scenes.records, 5, |_| {}).unwrap();
    assert_eq!((r.unconverged_solves, r.solves > 0), (0, true));
}

#[test]
fn compare_reports_eval_s_figures_and_ratios_against_the_first_model() {
    let dir = tempfile::tempdir().unwrap();
    let job = CompareJob {
        models: vec![DEFAULT_CCONV.into(), DEFAULT_ENERGY.into()],
        data: fixtures(),
        stride: 3,
        // One scene, so that the curves' means over rollouts are that scene's terms.
        scenes: Some(1),
    };
    let mut calls = 0;
    let out = run_compare(&job, |_| calls += 1).unwrap();
    assert!(calls >= 2);
    let mut scenes = load_split(&fixtures(), Split::Validation).unwrap();
    scenes.records.truncate(1);
    assert_eq!(out.scenes, 1);
    for (row, spec) in out.rows.iter().zip(&job.models) {
        assert_eq!(&row.model, spec);
        let m = models::load(spec).unwrap();
        let e = evaluate(&m, &scenes.records, 3, |_| {}).unwrap();
        let r = &row.report;
        assert_eq!(
            (r.err_n1, r.err_n2, r.whole_seq, r.mse_t, r.penetrations),
            (e.err_n1, e.err_n2, e.whole_seq, e.mse_t, e.penetrations)
        );
        assert_eq!(
            (r.density_error_avg_pct, r.density_error_max_pct),
            (e.density_error_avg_pct, e.density_error_max_pct)
        );
        // The curves are the per-frame terms of the same metrics: whole_seq is the mean over
        // the scored frames of their nearest distance, mse_T the last frame's.
        assert_eq!(r.diverged_scenes, 0);
        let scored: Vec<f64> = r.curves.iter().filter_map(|c| c.nearest).collect();
        let frames = scenes.records[0].frames;
        assert_eq!(r.curves.len(), frames);
        assert_eq!(scored.len(), (frames - 1) / 3 + 1);
        let mean = scored.iter().sum::<f64>() / scored.len() as f64;
        assert!(
            (mean - r.whole_seq).abs() <= 1e-12 * r.whole_seq,
            "{mean} {}",
            r.whole_seq
        );
        // The fixture's last frame is a scored one (frame 9, stride 3).
        let last = r
            .curves
            .last()
            .unwrap()
            .mse
            .expect("the last frame is scored");
        assert!((last - r.mse_t).abs() <= 1e-12 * r.mse_t);
    }
    let (a, b) = (&out.rows[0].report, &out.rows[1].report);
    assert_eq!(out.rows[0].ratio_to_first.err_n1, Some(1.0));
    assert_eq!(out.rows[1].ratio_to_first.err_n1, Some(b.err_n1 / a.err_n1));
    assert_eq!(
        out.rows[1].ratio_to_first.whole_seq,
        Some(b.whole_seq / a.whole_seq)
    );
    assert_eq!(out.rows[0].converged_fraction, None);
    assert!(out.rows[1].converged_fraction.is_some());
    // The JSON: the quoted keys in the quoted order, in the order given.
    let json = dir.path().join("c.json");
    out.write_json(&json).unwrap();
    let text = std::fs::read_to_string(&json).unwrap();
    let j: serde_json::Value = serde_json::from_str(&text).unwrap();
    let keys = [
        "model",
        "err_n1",
        "err_n2",
        "whole_seq",
        "mse_T",
        "ms_per_step",
        "density_error_avg_pct",
        "density_error_max_pct",
        "penetrations",
    ];
    for (k, spec) in job.models.iter().enumerate() {
        let row = &j["models"][k];
        assert_eq!(row["model"], spec.as_str());
        for key in &keys[1..] {
            assert!(row[key].is_number(), "{key}");
        }
    }
    let first = &text[text.find("\"model\"").unwrap()..];
    let positions: Vec<usize> = keys
        .iter()
        .map(|k| first.find(&format!("\"{k}\"")).unwrap())
        .collect();
    assert!(positions.windows(2).all(|w| w[0] < w[1]), "{positions:?}");
    assert_eq!(j["models"][1]["err_n1"].as_f64(), Some(b.err_n1));
    // One SVG per metric, one line per model, with axis labels and a legend.
    let files = out.write_svgs(&dir.path().join("svg")).unwrap();
    assert_eq!(files.len(), 4);
    for f in &files {
        let svg = std::fs::read_to_string(f).unwrap();
        assert!(
            svg.starts_with("<svg") || svg.contains("<svg"),
            "{}",
            f.display()
        );
        assert!(svg.contains("frame (1/50 s)") && svg.contains(DEFAULT_ENERGY));
        assert!(svg.matches("<polyline").count() >= 2, "{}", f.display());
    }
    let table = out.table();
    assert!(
        table.contains("(×") && table.contains(DEFAULT_CCONV),
        "{table}"
    );
}

#[test]
fn compare_refuses_no_models() {
    let job = CompareJob {
        models: vec![],
        data: fixtures(),
        stride: 5,
        scenes: None,
    };
    let e = run_compare(&job, |_| {}).err().unwrap().to_string();
    assert!(e.contains("at least one model"), "{e}");
}

#[test]
fn constrain_on_an_energy_model_is_refused() {
    let job = rivulet_learn::eval::EvalJob {
        model: DEFAULT_ENERGY.into(),
        data: fixtures(),
        stride: 5,
        scenes: None,
        project_boundary: false,
        constrain: vec![rivulet_learn::Method::Jacobi],
        constraint_config: None,
    };
    let e = rivulet_learn::eval::run_eval(&job, |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("energy model") && e.contains(DEFAULT_CCONV),
        "{e}"
    );
}

//! `report.html`: one self-contained page (images as data URIs, plots as inline SVG), and
//! the preview renders it shows.

use std::path::{Path, PathBuf};

use base64::Engine;
use plotters::prelude::*;
use rayon::prelude::*;
use rivulet_vision::render::Backdrop;
use rivulet_vision::sequence::SequenceSummary;

use crate::{file_error, particle_frames, Parameters, PipelineError, Progress, RunSummary};

/// The preview images of a run, by row: (title, [(caption, PNG file)]).
pub type Previews = Vec<(String, Vec<(String, PathBuf)>)>;

/// Width of the preview images, pixels.
const PREVIEW_WIDTH: u32 = 320;

fn pick(n: usize, k: usize) -> Vec<usize> {
    if n == 0 || k == 0 {
        return Vec::new();
    }
    if n <= k {
        return (0..n).collect();
    }
    (0..k).map(|i| i * (n - 1) / (k - 1).max(1)).collect()
}

fn thumbnail(img: &image::RgbImage) -> image::RgbImage {
    let (w, h) = img.dimensions();
    if w <= PREVIEW_WIDTH {
        return img.clone();
    }
    let nh = (h as u64 * PREVIEW_WIDTH as u64 / w as u64).max(1) as u32;
    image::imageops::resize(
        img,
        PREVIEW_WIDTH,
        nh,
        image::imageops::FilterType::Triangle,
    )
}

/// Renders the previews into `DIR/previews/`: input frames, masks, reconstructions and
/// predictions, `p.report.previews` of each, evenly spaced; and `prediction.mp4` of every
/// predicted frame when the system ffmpeg exists.
pub fn previews(
    p: &Parameters,
    recon: &SequenceSummary,
    progress: &mut dyn FnMut(Progress),
) -> Result<Previews, PipelineError> {
    let dir = p.out.join("previews");
    std::fs::create_dir_all(&dir).map_err(|e| file_error(&dir, format!("cannot create: {e}")))?;
    let camera = &p.reconstruct.camera;
    let backdrop = Backdrop::of_scene(camera.view(), &p.scene)?;
    let splat = rivulet_vision::render::SPLAT_SCALE * p.scene.solver.particle_radius;
    let k = p.report.previews;
    let save = |img: &image::RgbImage, name: &str| -> Result<PathBuf, PipelineError> {
        let path = dir.join(name);
        rivulet_vision::images::write_rgb(&path, &thumbnail(img))
            .map_err(|e| file_error(&path, format!("cannot write: {e}")))?;
        Ok(path)
    };
    let mut rows: Previews = Vec::new();

    let inputs = &recon.frame_files;
    let chosen = pick(inputs.len(), k);
    let mut row = Vec::new();
    let mut masks = Vec::new();
    for &i in &chosen {
        let img = rivulet_vision::images::read_rgb(&inputs[i])?;
        row.push((
            format!("frame {i}"),
            save(&img, &format!("input_{i:05}.png"))?,
        ));
        let mpath = p
            .out
            .join("reconstruction/masks")
            .join(format!("mask_{i:05}.png"));
        if mpath.is_file() {
            let m = rivulet_vision::images::read_mask(&mpath)?;
            let rgb = image::DynamicImage::ImageLuma8(m).to_rgb8();
            masks.push((
                format!("mask {i}"),
                save(&rgb, &format!("mask_{i:05}.png"))?,
            ));
        }
    }
    rows.push(("Input frames".into(), row));
    rows.push(("Fluid masks (segmentation)".into(), masks));

    let render_row = |files: &[PathBuf],
                      label: &str,
                      prefix: &str|
     -> Result<Vec<(String, PathBuf)>, PipelineError> {
        pick(files.len(), k)
            .into_par_iter()
            .map(|i| {
                let set = rivulet_particles::read_particles(&files[i])?;
                let f = backdrop.render(&set.positions, splat);
                let path = save(&f.rgb, &format!("{prefix}_{i:05}.png"))?;
                Ok((format!("{label} {i}"), path))
            })
            .collect()
    };
    let recon_files = particle_frames(&p.out.join("reconstruction"))?;
    rows.push((
        "Reconstructed particles".into(),
        render_row(&recon_files, "frame", "reconstruction")?,
    ));
    let pred_files = particle_frames(&p.out.join("prediction"))?;
    rows.push((
        "Prediction (frame 0 is the last observed frame)".into(),
        render_row(&pred_files, "frame", "prediction")?,
    ));
    if let Some(t) = &p.report.truth {
        let truth = particle_frames(t)?;
        let start = recon_files.len().saturating_sub(1);
        let after: Vec<PathBuf> = truth
            .iter()
            .skip(start)
            .take(pred_files.len())
            .cloned()
            .collect();
        if !after.is_empty() {
            rows.push((
                "Ground truth at the same frames".into(),
                render_row(&after, "frame", "truth")?,
            ));
        }
    }
    if rivulet_vision::sequence::ffmpeg_available() && !pred_files.is_empty() {
        let frames_dir = dir.join("prediction_frames");
        std::fs::create_dir_all(&frames_dir)
            .map_err(|e| file_error(&frames_dir, format!("cannot create: {e}")))?;
        pred_files
            .par_iter()
            .enumerate()
            .try_for_each(|(i, f)| -> Result<(), PipelineError> {
                let set = rivulet_particles::read_particles(f)?;
                let img = backdrop.render(&set.positions, splat).rgb;
                let path = frames_dir.join(format!("frame_{i:05}.png"));
                rivulet_vision::images::write_rgb(&path, &img)
                    .map_err(|e| file_error(&path, format!("cannot write: {e}")))
            })?;
        let mp4 = dir.join("prediction.mp4");
        if let Err(e) =
            rivulet_vision::sequence::encode_video(&frames_dir, (1.0 / p.velocity.dt).round(), &mp4)
        {
            progress(Progress::Warning(&e.to_string()));
        }
    }
    Ok(rows)
}

/// One line of a plot: its name, colour and points.
type Series<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

/// An SVG line plot of `series` (name, colour, points) against frame.
fn plot(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    let mut svg = String::new();
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.2.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    if pts.is_empty() {
        return format!("<p><em>{title}: no data</em></p>");
    }
    let (x0, x1) = pts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.0), b.max(p.0))
        });
    let (y0, y1) = pts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.1), b.max(p.1))
        });
    let pad = ((y1 - y0) * 0.05).max(1e-12 + y1.abs() * 1e-3);
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    {
        let root = SVGBackend::with_string(&mut svg, (560, 300)).into_drawing_area();
        let _ = root.fill(&WHITE);
        let chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad));
        if let Ok(mut chart) = chart {
            let _ = chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(y_label)
                .x_label_formatter(&|v| x_tick(*v))
                .y_label_formatter(&|v| tick(*v))
                .draw();
            for (name, colour, data) in series {
                let c = *colour;
                if let Ok(s) =
                    chart.draw_series(LineSeries::new(data.iter().copied(), c.stroke_width(2)))
                {
                    s.label(*name).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
                    });
                }
            }
            if series.len() > 1 {
                let _ = chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperRight)
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .draw();
            }
        }
        let _ = root.present();
    }
    svg
}

/// A y tick label with three significant digits: plain in 0.01–10⁴, else scientific.
fn tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if (0.01..1e4).contains(&a) {
        let decimals = (2 - a.log10().floor() as i32).max(0) as usize;
        format!("{v:.decimals$}")
    } else {
        format!("{v:.2e}")
    }
}

/// An x tick: frames as integers, other values (log10 ν) with up to two decimals, trailing
/// zeros dropped, so that neighbouring ticks never print the same.
fn x_tick(v: f64) -> String {
    if v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        let s = format!("{v:.2}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// The running mean over `w` points (the fine-tuning loss of single samples is noisy).
fn running_mean(v: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    (0..v.len())
        .map(|i| {
            let lo = i.saturating_sub(w - 1);
            let n = (i - lo + 1) as f64;
            (v[i].0, v[lo..=i].iter().map(|p| p.1).sum::<f64>() / n)
        })
        .collect()
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn data_uri(path: &Path) -> Result<String, PipelineError> {
    let bytes = std::fs::read(path).map_err(|e| file_error(path, format!("cannot read: {e}")))?;
    Ok(format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes)
    ))
}

fn indexed(v: &[f64], first: usize) -> Vec<(f64, f64)> {
    v.iter()
        .enumerate()
        .map(|(i, y)| ((i + first) as f64, *y))
        .collect()
}

/// Writes the self-contained `report.html`.
pub fn write_html(path: &Path, s: &RunSummary, previews: &Previews) -> Result<(), PipelineError> {
    let mut h = String::new();
    h.push_str("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n");
    h.push_str(&format!("<title>rivulet run: {}</title>\n", esc(&s.scene)));
    h.push_str(
        "<style>body{font-family:sans-serif;max-width:1160px;margin:1em auto;padding:0 1em;color:#222}\
         h1{font-size:1.5em}h2{font-size:1.15em;border-bottom:1px solid #ccc;padding-bottom:2px;margin-top:1.6em}\
         table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;font-size:.9em;vertical-align:top}\
         td.num{text-align:right;font-variant-numeric:tabular-nums}\
         .row{display:flex;flex-wrap:wrap;gap:8px}.row figure{margin:0}.row img{width:220px;border:1px solid #ddd}\
         figcaption{font-size:.8em;color:#555;text-align:center}.warn{color:#a40}\
         .plots{display:flex;flex-wrap:wrap;gap:12px}code{font-size:.85em;word-break:break-all}</style>\n",
    );
    h.push_str("</head><body>\n");
    h.push_str(&format!(
        "<h1>rivulet run — {}</h1>\n<p>{} observed frames of {} particles → {} predicted frames. Status: <b>{}</b>. Output: <code>{}</code>.</p>\n",
        esc(&s.scene),
        s.frames_observed,
        s.particles,
        s.prediction.frames,
        esc(&s.status),
        esc(&s.out.display().to_string())
    ));

    // Key figures.
    h.push_str("<h2>Results</h2>\n<table>\n");
    let mut row = |k: &str, v: String| {
        h.push_str(&format!(
            "<tr><th>{k}</th><td class=\"num\">{v}</td></tr>\n"
        ))
    };
    row(
        "fine-tuning err_n1 before → after (m)",
        format!(
            "{:.3e} → {:.3e}",
            s.finetune.err_n1_before, s.finetune.err_n1_after
        ),
    );
    row(
        "fine-tuning err_n2 before → after (m)",
        format!(
            "{:.3e} → {:.3e}",
            s.finetune.err_n2_before, s.finetune.err_n2_after
        ),
    );
    row("fine-tuning iterations", s.finetune.iterations.to_string());
    if let (Some(e), Some([lo, hi])) = (s.viscosity_estimate, s.viscosity_interval) {
        row(
            "viscosity estimate [interval] (m²/s)",
            format!("{e:.4} [{lo:.4}, {hi:.4}]"),
        );
    }
    row(
        "penetrations over the predicted frames",
        s.prediction.penetrations.to_string(),
    );
    row(
        "particles left out (inside a solid at the last observed frame)",
        s.prediction.dropped_in_solids.to_string(),
    );
    row(
        "density error avg / max (%)",
        format!(
            "{:.3} / {:.2}",
            s.prediction.density_error_avg_pct, s.prediction.density_error_max_pct
        ),
    );
    row(
        "ms per prediction step",
        format!("{:.1}", s.prediction.ms_per_step),
    );
    if let Some(t) = &s.truth {
        row(
            "Chamfer distance to the truth, mean over predicted frames (m²)",
            format!("{:.4e}", t.chamfer_mean),
        );
    }
    h.push_str("</table>\n");

    if s.flagged_frames.is_empty() {
        h.push_str("<p>Flagged frames: none (every frame was reconstructed as asked).</p>\n");
    } else {
        h.push_str(&format!(
            "<h2 class=\"warn\">Flagged frames ({})</h2>\n<p>Reconstructed as well as they could be, not as asked.</p>\n<table><tr><th>frame</th><th>reason</th></tr>\n",
            s.flagged_frames.len()
        ));
        for f in &s.flagged_frames {
            h.push_str(&format!(
                "<tr><td class=\"num\">{}</td><td>{}</td></tr>\n",
                f.frame,
                esc(&f.reason)
            ));
        }
        h.push_str("</table>\n");
    }

    // Images.
    for (title, items) in previews {
        if items.is_empty() {
            continue;
        }
        h.push_str(&format!("<h2>{}</h2>\n<div class=\"row\">\n", esc(title)));
        for (cap, p) in items {
            h.push_str(&format!(
                "<figure><img src=\"{}\" alt=\"{}\"><figcaption>{}</figcaption></figure>\n",
                data_uri(p)?,
                esc(cap),
                esc(cap)
            ));
        }
        h.push_str("</div>\n");
    }

    // Plots.
    h.push_str("<h2>Plots</h2>\n<div class=\"plots\">\n");
    let loss: Vec<(f64, f64)> = s
        .finetune
        .loss
        .iter()
        .enumerate()
        .map(|(i, y)| ((i + 1) as f64, *y))
        .collect();
    if loss.is_empty() {
        h.push_str(&format!(
            "<p><em>No fine-tuning loss: {}</em></p>\n",
            esc(s.finetune.note.as_deref().unwrap_or("no iterations"))
        ));
    } else {
        let mean = running_mean(&loss, 5);
        h.push_str(&plot(
            "Fine-tuning loss (one sample per iteration)",
            "iteration",
            "loss",
            &[
                ("loss", RGBColor(150, 170, 230), loss),
                ("running mean of 5", BLUE, mean),
            ],
        ));
    }
    if let Some(v) = &s.finetune.viscosity {
        let pts: Vec<(f64, f64)> = v.curve.iter().map(|(nu, e)| (nu.log10(), *e)).collect();
        let (title, axis, name) = match v.method {
            crate::ViscosityFitMethod::Solver => (
                "Viscosity fit: the reference solver's silhouettes against the video's masks",
                "mean 1 − IoU",
                "1 − IoU",
            ),
            crate::ViscosityFitMethod::Network => (
                "Viscosity fit: err_n2 against the network's viscosity input",
                "err_n2 (m)",
                "err_n2",
            ),
        };
        // The estimate as a vertical line across the curve's range.
        let finite = pts.iter().map(|p| p.1).filter(|y| y.is_finite());
        let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
        let x = v.viscosity_estimate.log10();
        h.push_str(&plot(
            title,
            "log10 viscosity (m²/s)",
            axis,
            &[(name, BLUE, pts), ("estimate", RED, vec![(x, lo), (x, hi)])],
        ));
        for note in &v.notes {
            h.push_str(&format!("<p>Viscosity fit: {}</p>\n", esc(note)));
        }
    }
    h.push_str(&plot(
        "Density error over the predicted frames",
        "predicted frame",
        "mean max(ρ/ρ0−1,0) %",
        &[(
            "density error",
            RED,
            indexed(&s.prediction.density_error_per_frame_pct, 1),
        )],
    ));
    h.push_str(&plot(
        "Energy over the predicted frames",
        "predicted frame",
        "½|v|² + g·y (J/kg)",
        &[("energy", GREEN, indexed(&s.prediction.energy_per_frame, 1))],
    ));
    if let Some(t) = &s.truth {
        h.push_str(&plot(
            "Error against the truth",
            "prediction frame (0 = last observed)",
            "Chamfer distance (m²)",
            &[("prediction", BLUE, indexed(&t.chamfer_per_frame, 0))],
        ));
        h.push_str(&plot(
            "Reconstruction error against the truth",
            "observed frame",
            "Chamfer distance (m²)",
            &[(
                "reconstruction",
                MAGENTA,
                indexed(&t.reconstruction_chamfer, 0),
            )],
        ));
    }
    h.push_str("</div>\n");

    // Timings and parameters.
    let t = &s.stage_times_s;
    h.push_str("<h2>Stage timings (s)</h2>\n<table>\n");
    for (k, v) in [
        ("reconstruction", t.reconstruct_s),
        ("velocity", t.velocity_s),
        ("fine-tuning", t.finetune_s),
        ("prediction", t.predict_s),
        ("report", t.report_s),
        ("total (this invocation)", s.wall_s),
    ] {
        h.push_str(&format!(
            "<tr><th>{k}</th><td class=\"num\">{v:.1}</td></tr>\n"
        ));
    }
    h.push_str("</table>\n<h2>Parameters</h2>\n<table>\n");
    for (k, v) in &s.parameters {
        h.push_str(&format!(
            "<tr><th>{}</th><td><code>{}</code></td></tr>\n",
            esc(k),
            esc(v)
        ));
    }
    h.push_str("</table>\n</body></html>\n");
    rivulet_particles::atomic_write(path, |w| w.write_all(h.as_bytes()))
        .map_err(|e| file_error(path, format!("cannot write: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_and_running_mean() {
        assert_eq!(tick(0.0), "0");
        assert_eq!(tick(0.1234), "0.123");
        assert_eq!(tick(12.345), "12.3");
        assert_eq!(tick(2000.0), "2000");
        assert_eq!(tick(0.00123), "1.23e-3");
        assert_eq!(x_tick(20.0), "20");
        assert_eq!(x_tick(-2.5), "-2.5");
        assert_eq!(x_tick(1.25), "1.25");
        assert_eq!(x_tick(-0.1), "-0.1");
        let v: Vec<(f64, f64)> = (0..6).map(|i| (i as f64, i as f64)).collect();
        let m = running_mean(&v, 3);
        // Brute force: the mean of the last ≤ 3 values.
        for (i, (_, y)) in m.iter().enumerate() {
            let lo = i.saturating_sub(2);
            let want = (lo..=i).map(|j| j as f64).sum::<f64>() / (i - lo + 1) as f64;
            assert!((y - want).abs() < 1e-12);
        }
        assert_eq!(pick(10, 3), vec![0, 4, 9]);
        assert_eq!(pick(2, 5), vec![0, 1]);
    }
}

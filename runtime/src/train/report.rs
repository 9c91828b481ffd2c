//! PNG output: learning curves (`reverie plot`), interval charts of aggregate scores and grouped
//! points with error bars (`reverie protocol report`), and Dreamer-style open-loop prediction
//! strips.
//!
//! Text needs a TrueType font: `REVERIE_FONT` names one, else DejaVu Sans / Liberation Sans are
//! looked up at their usual Linux paths; without any font the images are drawn without text.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Context, Result};
use candle_core::Tensor;
use plotters::prelude::*;

fn font_available() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let mut candidates: Vec<String> = std::env::var("REVERIE_FONT").into_iter().collect();
        candidates.extend(
            [
                "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/TTF/DejaVuSans.ttf",
                "/usr/share/fonts/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
            ]
            .map(String::from),
        );
        for c in candidates {
            if let Ok(bytes) = std::fs::read(&c) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// One curve: label and points, with an optional shaded band (x, low, high) around it, such as
/// the spread over seeds (empty: none).
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub band: Vec<(f64, f64, f64)>,
}

impl Series {
    pub fn line(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            label: label.into(),
            points,
            band: Vec::new(),
        }
    }
}

/// A white PNG canvas of `size` pixels, titled when a font is available.
fn canvas<'a>(
    path: &'a Path,
    size: (u32, u32),
    title: &str,
    title_px: u32,
    text: bool,
) -> Result<DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>> {
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    if !text {
        return Ok(root);
    }
    root.titled(title, ("sans-serif", title_px))
        .map_err(|e| anyhow!("{e}"))
}

/// The series labels of a chart, boxed in its upper right corner.
fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
) -> Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| anyhow!("{e}"))
}

/// Draws panels (title, y label, series) stacked vertically into one PNG, x = frames.
pub fn plot_panels(path: &Path, title: &str, panels: &[(String, Vec<Series>)]) -> Result<()> {
    let text = font_available();
    let h = 300 * panels.len().max(1) as u32 + if text { 40 } else { 0 };
    let root = canvas(path, (900, h), title, 22, text)?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    let colours = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    for (area, (ylabel, series)) in areas.iter().zip(panels) {
        let pts = series.iter().flat_map(|s| {
            let band = s.band.iter().flat_map(|&(x, lo, hi)| [(x, lo), (x, hi)]);
            s.points.iter().copied().chain(band)
        });
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (x, y) in pts {
            if y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
        if x0 > x1 {
            continue;
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        let pad = ((y1 - y0) * 0.05).max(1e-6);
        // Headroom above the curves for the legend (upper right), a line per series.
        let top = if text {
            (y1 - y0).max(1e-6) * (0.08 + 0.09 * series.len() as f64)
        } else {
            pad
        };
        let mut chart = ChartBuilder::on(area);
        chart.margin(12);
        if text {
            chart.x_label_area_size(35).y_label_area_size(60);
        }
        let mut chart = chart
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + top))
            .map_err(|e| anyhow!("{e}"))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("frames").y_desc(ylabel.as_str());
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| anyhow!("{e}"))?;
        for (i, s) in series.iter().enumerate() {
            let c = colours[i % colours.len()];
            if !s.band.is_empty() {
                let outline = s.band.iter().map(|&(x, lo, _)| (x, lo));
                let outline = outline.chain(s.band.iter().rev().map(|&(x, _, hi)| (x, hi)));
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        outline.collect::<Vec<_>>(),
                        c.mix(0.15).filled(),
                    )))
                    .map_err(|e| anyhow!("{e}"))?;
            }
            // A sparse curve (evaluations) gets its points marked, so each measurement shows.
            if s.points.len() <= 40 {
                chart
                    .draw_series(s.points.iter().map(|&p| Circle::new(p, 4, c.filled())))
                    .map_err(|e| anyhow!("{e}"))?;
            }
            let drawn = chart
                .draw_series(LineSeries::new(s.points.iter().copied(), c.stroke_width(2)))
                .map_err(|e| anyhow!("{e}"))?;
            if text {
                drawn
                    .label(s.label.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
            }
        }
        if text {
            legend(&mut chart)?;
        }
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// One row of an interval chart: a point estimate and its interval.
pub struct Interval {
    pub label: String,
    pub value: f64,
    pub low: f64,
    pub high: f64,
}

/// Draws panels (title, rows) side by side into one PNG, rliable's way: a row per label, its
/// interval as a bar and its point estimate as a dot, on a shared x axis.
pub fn plot_intervals(path: &Path, title: &str, panels: &[(String, Vec<Interval>)]) -> Result<()> {
    let text = font_available();
    let n = panels.iter().map(|p| p.1.len()).max().unwrap_or(0).max(1);
    let h = 90 + 45 * n as u32;
    let root = canvas(
        path,
        (500 * panels.len().max(1) as u32 + 220, h),
        title,
        20,
        text,
    )?;
    let (x0, x1) = panels
        .iter()
        .flat_map(|p| p.1.iter())
        .filter(|i| i.low.is_finite() && i.high.is_finite())
        .fold((f64::MAX, f64::MIN), |(a, b), i| {
            (a.min(i.low), b.max(i.high))
        });
    if x0 > x1 {
        anyhow::bail!("no finite interval to draw into {}", path.display());
    }
    let pad = ((x1 - x0) * 0.08).max(1e-3);
    let colours = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    // The first panel carries the row labels.
    let (first, rest) = root.split_horizontally(720);
    let mut areas = vec![first];
    if panels.len() > 1 {
        areas.extend(rest.split_evenly((1, panels.len() - 1)));
    }
    for (k, (area, (name, rows))) in areas.iter().zip(panels).enumerate() {
        let mut chart = ChartBuilder::on(area);
        chart.margin(12);
        if text {
            chart
                .x_label_area_size(35)
                .y_label_area_size(if k == 0 { 220 } else { 10 })
                .caption(name.as_str(), ("sans-serif", 18));
        }
        let labels: Vec<String> = rows.iter().map(|r| r.label.clone()).collect();
        let mut chart = chart
            .build_cartesian_2d((x0 - pad)..(x1 + pad), -0.5..(rows.len() as f64 - 0.5))
            .map_err(|e| anyhow!("{e}"))?;
        let fmt = |y: &f64| {
            let i = y.round();
            if (y - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < labels.len() && k == 0 {
                labels[i as usize].clone()
            } else {
                String::new()
            }
        };
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("normalised score")
                .y_labels(rows.len() * 2 + 1)
                .y_label_formatter(&fmt)
                .disable_y_mesh();
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| anyhow!("{e}"))?;
        for (i, r) in rows.iter().enumerate() {
            let c = colours[i % colours.len()];
            let y = i as f64;
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(r.low, y - 0.25), (r.high, y + 0.25)],
                    c.mix(0.35).filled(),
                )))
                .map_err(|e| anyhow!("{e}"))?;
            chart
                .draw_series(std::iter::once(Circle::new((r.value, y), 5, c.filled())))
                .map_err(|e| anyhow!("{e}"))?;
        }
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// One series of a grouped chart: per group its point estimate and spread (value, low, high),
/// or `None` where the group has no measurement.
pub struct GroupSeries {
    pub label: String,
    pub values: Vec<Option<(f64, f64, f64)>>,
}

/// Draws grouped points with error bars into one PNG: a group per x position (named by
/// `groups`), each series a colour offset within the group, `y_desc` on the y axis, a legend.
pub fn plot_groups(
    path: &Path,
    title: &str,
    y_desc: &str,
    groups: &[String],
    series: &[GroupSeries],
) -> Result<()> {
    let text = font_available();
    let w = (260 + 170 * groups.len() as u32).max(900);
    let root = canvas(path, (w, 460), title, 20, text)?;
    let (y0, y1) = series
        .iter()
        .flat_map(|s| s.values.iter().flatten())
        .filter(|v| v.1.is_finite() && v.2.is_finite())
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v.1), b.max(v.2)));
    if y0 > y1 {
        anyhow::bail!("no finite value to draw into {}", path.display());
    }
    let pad = ((y1 - y0) * 0.08).max(1e-3);
    // Headroom for the legend, a line per series.
    let top = if text {
        (y1 - y0).max(1e-3) * (0.1 + 0.1 * series.len() as f64)
    } else {
        pad
    };
    let n = groups.len().max(1);
    let mut chart = ChartBuilder::on(&root);
    chart.margin(12);
    if text {
        chart.x_label_area_size(40).y_label_area_size(60);
    }
    let mut chart = chart
        .build_cartesian_2d(-0.5..(n as f64 - 0.5), (y0 - pad)..(y1 + top))
        .map_err(|e| anyhow!("{e}"))?;
    let fmt = |x: &f64| {
        let i = x.round();
        if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < groups.len() {
            groups[i as usize].clone()
        } else {
            String::new()
        }
    };
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_labels(2 * n + 1)
            .x_label_formatter(&fmt)
            .disable_x_mesh()
            .y_desc(y_desc);
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(|e| anyhow!("{e}"))?;
    let colours = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    let k = series.len().max(1) as f64;
    for (j, s) in series.iter().enumerate() {
        let c = colours[j % colours.len()];
        let dx = (j as f64 - (k - 1.0) / 2.0) * 0.5 / k;
        let at: Vec<(f64, (f64, f64, f64))> = s
            .values
            .iter()
            .enumerate()
            .filter_map(|(i, v)| Some((i as f64 + dx, (*v)?)))
            .collect();
        chart
            .draw_series(at.iter().map(|&(x, (_, lo, hi))| {
                PathElement::new(vec![(x, lo), (x, hi)], c.stroke_width(2))
            }))
            .map_err(|e| anyhow!("{e}"))?;
        let drawn = chart
            .draw_series(
                at.iter()
                    .map(|&(x, (v, _, _))| Circle::new((x, v), 6, c.filled())),
            )
            .map_err(|e| anyhow!("{e}"))?;
        if text {
            drawn
                .label(s.label.as_str())
                .legend(move |(x, y)| Circle::new((x + 10, y), 5, c.filled()));
        }
    }
    if text {
        legend(&mut chart)?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// Moving average over `w` points (for noisy episode returns).
pub fn smooth(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let w = w.max(1);
    (0..points.len())
        .map(|i| {
            let lo = i.saturating_sub(w - 1);
            let s: f64 = points[lo..=i].iter().map(|p| p.1).sum();
            (points[i].0, s / (i - lo + 1) as f64)
        })
        .collect()
}

/// Dreamer's open-loop strip: for each sequence three rows — real frames, the model's frames
/// (reconstructions for the first `context` steps, then open-loop predictions from the prior
/// with the replayed actions) and the error (|pred − real|, amplified ×2 around mid grey).
/// `real`, `pred`: (B, T, C, H, W) in [−0.5, 0.5] (pred may exceed it; it is clamped).
pub fn openloop_strip(real: &Tensor, pred: &Tensor, context: usize, path: &Path) -> Result<()> {
    let (b, t, c, h, w) = real.dims5()?;
    let cols = t.min(25);
    let stride = (t / cols).max(1);
    let real = real.flatten_all()?.to_vec1::<f32>()?;
    let pred = pred.flatten_all()?.to_vec1::<f32>()?;
    let (ww, hh) = ((cols * (w + 1)) as u32, (b * 3 * (h + 1)) as u32);
    let root = BitMapBackend::new(path, (ww, hh)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let px = |v: f32| ((v + 0.5).clamp(0.0, 1.0) * 255.0) as u8;
    for s in 0..b {
        for col in 0..cols {
            let ti = col * stride;
            for (row, kind) in [(0, 0), (1, 1), (2, 2)] {
                let oy = ((s * 3 + row) * (h + 1)) as i32;
                let ox = (col * (w + 1)) as i32;
                for y in 0..h {
                    for x in 0..w {
                        let mut rgb = [0u8; 3];
                        for (ch, out) in rgb.iter_mut().enumerate().take(c.min(3)) {
                            let i = (((s * t + ti) * c + ch) * h + y) * w + x;
                            *out = match kind {
                                0 => px(real[i]),
                                1 => px(pred[i]),
                                _ => px((pred[i] - real[i]).abs() * 2.0 - 0.5),
                            };
                        }
                        if c == 1 {
                            rgb = [rgb[0]; 3];
                        }
                        root.draw_pixel(
                            (ox + x as i32, oy + y as i32),
                            &RGBColor(rgb[0], rgb[1], rgb[2]),
                        )
                        .map_err(|e| anyhow!("{e}"))?;
                    }
                }
                if ti < context && row == 1 {
                    // A red tick above reconstructed (context) frames.
                    for x in 0..w as i32 / 4 {
                        root.draw_pixel((ox + x, oy), &RED)
                            .map_err(|e| anyhow!("{e}"))?;
                    }
                }
            }
        }
    }
    root.present()
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

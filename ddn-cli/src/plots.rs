//! PNG charts (plotters, with the DejaVu Sans font compiled in so no system font is needed).

use std::path::Path;
use std::sync::Once;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;

static FONT: Once = Once::new();

pub fn register_font() {
    FONT.call_once(|| {
        // The bytes are DejaVu Sans, compiled in; a failure here would leave labels blank,
        // which the chart tests would catch.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

pub type DrawResult = std::result::Result<(), Box<dyn std::error::Error + Send + Sync + 'static>>;

const BAR: RGBColor = RGBColor(52, 101, 164);

/// A bar chart of `bars` (label, value) written to `path` as PNG. Short labels (numbers)
/// give vertical bars; word labels give horizontal bars, one readable row per label.
pub fn bar_chart(
    path: &Path,
    title: &str,
    category: &str,
    value: &str,
    bars: &[(String, f64)],
) -> Result<()> {
    let words = bars.iter().any(|(l, _)| l.len() > 3);
    atomic_png(path, "chart", |tmp| {
        if words {
            horizontal(tmp, title, value, bars)
        } else {
            vertical(tmp, title, category, value, bars)
        }
    })
}

fn max_value(bars: &[(String, f64)]) -> f64 {
    bars.iter().map(|b| b.1).fold(0.0f64, f64::max).max(1.0) * 1.08
}

fn vertical(path: &Path, title: &str, x: &str, y: &str, bars: &[(String, f64)]) -> DrawResult {
    let n = bars.len().max(1);
    let root = BitMapBackend::new(path, (800, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d((0..n).into_segmented(), 0.0..max_value(bars))?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_desc(x)
        .y_desc(y)
        .x_labels(n)
        .label_style(("sans-serif", 14))
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(i) => bars.get(*i).map(|b| b.0.clone()).unwrap_or_default(),
            _ => String::new(),
        })
        .draw()?;
    chart.draw_series(bars.iter().enumerate().map(|(i, (_, v))| {
        let mut bar = Rectangle::new(
            [
                (SegmentValue::Exact(i), 0.0),
                (SegmentValue::Exact(i + 1), *v),
            ],
            BAR.filled(),
        );
        bar.set_margin(0, 0, 3, 3);
        bar
    }))?;
    root.present()?;
    Ok(())
}

fn horizontal(path: &Path, title: &str, x: &str, bars: &[(String, f64)]) -> DrawResult {
    let n = bars.len().max(1);
    let height = (90 + 17 * n as u32).max(300);
    let label_px = bars.iter().map(|b| b.0.len()).max().unwrap_or(4) as u32 * 8 + 16;
    let root = BitMapBackend::new(path, (820, height)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(label_px)
        .build_cartesian_2d(0.0..max_value(bars), (0..n).into_segmented())?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .x_desc(x)
        .y_labels(n)
        .label_style(("sans-serif", 13))
        .y_label_formatter(&|v| match v {
            // Row 0 at the top: the largest bar first when the input is sorted.
            SegmentValue::CenterOf(i) => bars
                .get(n - 1 - *i)
                .map(|b| b.0.clone())
                .unwrap_or_default(),
            _ => String::new(),
        })
        .draw()?;
    chart.draw_series(bars.iter().enumerate().map(|(i, (_, v))| {
        let row = n - 1 - i;
        let mut bar = Rectangle::new(
            [
                (0.0, SegmentValue::Exact(row)),
                (*v, SegmentValue::Exact(row + 1)),
            ],
            BAR.filled(),
        );
        bar.set_margin(2, 2, 0, 0);
        bar
    }))?;
    root.present()?;
    Ok(())
}

/// Draws with `draw` into a temporary PNG beside `path`, then renames it over `path`, so a
/// reader never sees half a picture; a failure says `cannot draw the {what} {path}`.
pub fn atomic_png(path: &Path, what: &str, draw: impl FnOnce(&Path) -> DrawResult) -> Result<()> {
    register_font();
    let name = path
        .file_name()
        .map_or_else(|| "plot.png".into(), |n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(".{name}.tmp.png"));
    draw(&tmp)
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("cannot draw the {what} {}", path.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// One line of a [`line_chart`]: its points, colour and width, a legend label (none: not
/// in the legend) and whether its points are marked.
struct Line {
    label: Option<String>,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    width: u32,
    dots: bool,
}

/// Trailing means over the last 20 points (fewer at the start, so the curve does not lag
/// there).
fn trailing_mean(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    (0..points.len())
        .map(|i| {
            let w = &points[i.saturating_sub(19)..=i];
            (
                points[i].0,
                w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64,
            )
        })
        .collect()
}

/// The top of a chart's y axis: 5% above the largest value, and at least 1.05.
fn y_top(lines: &[Line]) -> f64 {
    lines
        .iter()
        .flat_map(|l| l.points.iter().map(|p| p.1))
        .fold(1.0f64, f64::max)
        * 1.05
}

/// A chart of `lines` against the step, with a legend, written atomically to `path`.
fn line_chart(
    path: &Path,
    title: &str,
    y_desc: &str,
    y: std::ops::Range<f64>,
    lines: &[Line],
) -> Result<()> {
    let xmax = lines
        .iter()
        .flat_map(|l| l.points.iter().map(|p| p.0))
        .fold(1.0f64, f64::max);
    atomic_png(path, "loss curves", |tmp| {
        let root = BitMapBackend::new(tmp, (800, 480)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..xmax, y)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc(y_desc)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .label_style(("sans-serif", 14))
            .draw()?;
        for l in lines {
            let (c, w) = (l.color, l.width);
            let series =
                chart.draw_series(LineSeries::new(l.points.iter().copied(), c.stroke_width(w)))?;
            if let Some(label) = &l.label {
                series.label(label.as_str()).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], c.stroke_width(w))
                });
            }
            if l.dots {
                chart.draw_series(l.points.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        root.present()?;
        Ok(())
    })
}

/// loss.png: the training loss of every step (faint) and its moving average, and the
/// validation loss, against the step.
pub fn loss_curves(path: &Path, history: &[ddn_attribute::LogEntry]) -> Result<()> {
    if history.is_empty() {
        return Ok(());
    }
    let train: Vec<(f64, f64)> = history
        .iter()
        .map(|e| (e.step as f64, f64::from(e.train_loss)))
        .collect();
    let val: Vec<(f64, f64)> = history
        .iter()
        .filter_map(|e| e.val_loss.map(|v| (e.step as f64, f64::from(v))))
        .collect();
    let ymax = train.iter().chain(&val).map(|p| p.1).fold(0.0f64, f64::max) * 1.05;
    let ymin = train
        .iter()
        .chain(&val)
        .map(|p| p.1)
        .fold(f64::MAX, f64::min)
        * 0.95;
    let lines = [
        Line {
            label: None,
            points: train.clone(),
            color: RGBColor(170, 190, 220),
            width: 1,
            dots: false,
        },
        Line {
            label: Some("train (mean of the last 20 steps)".into()),
            points: trailing_mean(&train),
            color: BAR,
            width: 2,
            dots: false,
        },
        Line {
            label: Some("validation".into()),
            points: val,
            color: PALETTE[3],
            width: 2,
            dots: true,
        },
    ];
    line_chart(
        path,
        "Attribute module: InfoNCE loss",
        "loss",
        ymin..ymax,
        &lines,
    )
}

/// attributes.png: panels of 2-D points coloured by group, with the group names as legend.
pub fn projection(
    path: &Path,
    groups: &[String],
    labels: &[usize],
    panels: [(String, Vec<[f64; 2]>); 2],
) -> Result<()> {
    let legend_h = 22 * groups.len() as u32 + 20;
    atomic_png(path, "projection", |tmp| {
        let root = BitMapBackend::new(tmp, (1400, 640 + legend_h)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, legend) = root.split_vertically(640);
        let halves = top.split_evenly((1, 2));
        for (area, (title, pts)) in halves.iter().zip(&panels) {
            let span = |k: usize| {
                let lo = pts.iter().map(|p| p[k]).fold(f64::MAX, f64::min);
                let hi = pts.iter().map(|p| p[k]).fold(f64::MIN, f64::max);
                let pad = (hi - lo).max(1e-6) * 0.08;
                (lo - pad)..(hi + pad)
            };
            let mut chart = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(30)
                .y_label_area_size(44)
                .build_cartesian_2d(span(0), span(1))?;
            chart
                .configure_mesh()
                .x_desc("PC 1")
                .y_desc("PC 2")
                .label_style(("sans-serif", 12))
                .draw()?;
            chart.draw_series(pts.iter().zip(labels).map(|(p, &g)| {
                Circle::new((p[0], p[1]), 5, PALETTE[g % PALETTE.len()].filled())
            }))?;
        }
        for (g, name) in groups.iter().enumerate() {
            let y = 10 + 22 * g as i32;
            let c = PALETTE[g % PALETTE.len()];
            legend.draw(&Circle::new((40, y + 8), 6, c.filled()))?;
            legend.draw(&Text::new(name.clone(), (56, y), ("sans-serif", 16)))?;
        }
        root.present()?;
        Ok(())
    })
}

/// loss.png of a perception run: the total and each part of the loss, as 20-step means.
pub fn perception_curves(
    path: &Path,
    log: &[ddn_grounding::train::PerceptionLogEntry],
) -> Result<()> {
    if log.is_empty() {
        return Ok(());
    }
    type Part = (
        &'static str,
        fn(&ddn_grounding::train::PerceptionLogEntry) -> f32,
    );
    let parts: [Part; 5] = [
        ("total", |e| e.total),
        ("heatmap (focal)", |e| e.heat),
        ("boxes (1 - GIoU)", |e| e.boxes),
        ("embedding InfoNCE", |e| e.embedding),
        ("depth (|log error|)", |e| e.depth),
    ];
    // The depth line only for a front end with the depth head.
    let has_depth = log.iter().any(|e| e.depth > 0.0);
    let lines: Vec<Line> = parts
        .iter()
        .filter(|(name, _)| has_depth || !name.starts_with("depth"))
        .enumerate()
        .map(|(i, (name, f))| {
            let raw: Vec<(f64, f64)> = log
                .iter()
                .map(|e| (e.step as f64, f64::from(f(e))))
                .collect();
            Line {
                label: Some((*name).to_owned()),
                points: trailing_mean(&raw),
                color: PALETTE[i % PALETTE.len()],
                width: 2,
                dots: false,
            }
        })
        .collect();
    let ymax = lines
        .iter()
        .flat_map(|l| l.points.iter().map(|p| p.1))
        .fold(0.0f64, f64::max)
        .max(1e-3)
        * 1.05;
    line_chart(
        path,
        "Perception front end: training loss",
        "loss (mean of the last 20 steps)",
        0.0..ymax,
        &lines,
    )
}

/// refiner.png of a perception run: the box refiner's training loss (1 − GIoU, mean of
/// the last 20 steps) against the step.
pub fn refiner_curve(path: &Path, log: &[(usize, f32)]) -> Result<()> {
    if log.is_empty() {
        return Ok(());
    }
    let raw: Vec<(f64, f64)> = log.iter().map(|&(s, l)| (s as f64, f64::from(l))).collect();
    let lines = [Line {
        label: Some("refined boxes (1 - GIoU)".into()),
        points: trailing_mean(&raw),
        color: PALETTE[0],
        width: 2,
        dots: false,
    }];
    let ymax = y_top(&lines);
    line_chart(
        path,
        "Box refiner: training loss",
        "loss (mean of the last 20 steps)",
        0.0..ymax,
        &lines,
    )
}

/// curves.png of a policy run: the training loss and action accuracy (20-step means), and
/// after each validated epoch the offline validation accuracy and the closed-loop
/// validation NSR, against the optimiser step.
pub fn policy_curves(
    path: &Path,
    log: &[ddn_policy::learned::train::PolicyLogEntry],
    validation: &[ddn_policy::learned::train::ValidationEntry],
    steps_per_epoch: usize,
) -> Result<()> {
    if log.is_empty() {
        return Ok(());
    }
    let series = |f: fn(&ddn_policy::learned::train::PolicyLogEntry) -> f32| -> Vec<(f64, f64)> {
        let raw: Vec<(f64, f64)> = log
            .iter()
            .map(|e| (e.step as f64, f64::from(f(e))))
            .collect();
        trailing_mean(&raw)
    };
    let at = |epoch: usize| (epoch * steps_per_epoch) as f64;
    let mut lines = vec![
        Line {
            label: Some("training loss (cross-entropy)".into()),
            points: series(|e| e.loss),
            color: PALETTE[0],
            width: 2,
            dots: false,
        },
        Line {
            label: Some("training action accuracy".into()),
            points: series(|e| e.accuracy),
            color: PALETTE[1],
            width: 2,
            dots: false,
        },
        Line {
            label: Some("validation action accuracy".into()),
            points: validation
                .iter()
                .map(|v| (at(v.epoch), f64::from(v.accuracy)))
                .collect(),
            color: PALETTE[2],
            width: 2,
            dots: true,
        },
    ];
    let nsr: Vec<(f64, f64)> = validation
        .iter()
        .filter_map(|v| v.nsr.map(|n| (at(v.epoch), f64::from(n))))
        .collect();
    if !nsr.is_empty() {
        lines.push(Line {
            label: Some("validation NSR (closed loop)".into()),
            points: nsr,
            color: PALETTE[3 % PALETTE.len()],
            width: 2,
            dots: true,
        });
    }
    let ymax = y_top(&lines);
    line_chart(
        path,
        "DDN policy: behaviour cloning",
        "loss / share",
        0.0..ymax,
        &lines,
    )
}

/// curves.png of a selector run: the training loss and selection accuracy (20-step means),
/// and after each epoch the validation loss and selection accuracy, against the step.
pub fn grounding_curves(
    path: &Path,
    log: &[ddn_grounding::vg::VgLogEntry],
    validation: &[ddn_grounding::vg::VgValidation],
    steps_per_epoch: usize,
) -> Result<()> {
    if log.is_empty() {
        return Ok(());
    }
    let series = |f: fn(&ddn_grounding::vg::VgLogEntry) -> f32| -> Vec<(f64, f64)> {
        let raw: Vec<(f64, f64)> = log
            .iter()
            .map(|e| (e.step as f64, f64::from(f(e))))
            .collect();
        trailing_mean(&raw)
    };
    let at = |epoch: usize| (epoch * steps_per_epoch) as f64;
    let val = |f: fn(&ddn_grounding::vg::VgValidation) -> f32| -> Vec<(f64, f64)> {
        validation
            .iter()
            .map(|v| (at(v.epoch), f64::from(f(v))))
            .collect()
    };
    let lines = [
        ("training loss", series(|e| e.loss), false),
        ("training selection accuracy", series(|e| e.accuracy), false),
        ("validation loss", val(|v| v.loss), true),
        ("validation selection accuracy", val(|v| v.accuracy), true),
    ]
    .into_iter()
    .enumerate()
    .map(|(i, (label, points, dots))| Line {
        label: Some(label.into()),
        points,
        color: PALETTE[i % PALETTE.len()],
        width: 2,
        dots,
    })
    .collect::<Vec<_>>();
    let ymax = y_top(&lines);
    line_chart(
        path,
        "DDN visual-grounding selector",
        "loss / share",
        0.0..ymax,
        &lines,
    )
}

/// One line of [`learning_curve`]: its label and its points (x, y, ± standard error).
pub type ErrorSeries = (String, Vec<(f64, f64, f64)>);

/// A log axis's tick label: 1, 2 and 5 times a power of ten are written, the ticks between
/// them left blank (written, 6,000 to 10,000 ran into each other).
fn log_tick_label(v: f64) -> String {
    if v.is_nan() || v <= 0.0 {
        return String::new();
    }
    let mantissa = v / 10f64.powf(v.log10().floor());
    if [1.0, 2.0, 5.0, 10.0]
        .iter()
        .any(|m| (mantissa - m).abs() < 1e-6 * m)
    {
        format!("{v:.0}")
    } else {
        String::new()
    }
}

/// learning_curve.png: NSR of each setting (with ± one standard error) and their mean
/// against the number of training trajectories on a log axis, and each reference agent's
/// mean NSR as a dashed level.
pub fn learning_curve(
    path: &Path,
    settings: &[ErrorSeries],
    mean: &[(f64, f64)],
    levels: &[(String, f64)],
) -> Result<()> {
    let xs = || mean.iter().map(|p| p.0);
    let (x0, x1) = (
        xs().fold(f64::INFINITY, f64::min),
        xs().fold(1.0f64, f64::max),
    );
    let top = settings
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.1 + q.2))
        .chain(levels.iter().map(|l| l.1))
        .fold(0.05f64, f64::max)
        * 1.15;
    atomic_png(path, "learning curve", |tmp| {
        let root = BitMapBackend::new(tmp, (800, 480)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("NSR against training trajectories", ("sans-serif", 22))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d((x0 / 1.3..x1 * 1.3).log_scale(), 0.0..top)?;
        chart
            .configure_mesh()
            .x_desc("training trajectories (log scale)")
            .y_desc("NSR")
            .x_label_formatter(&|v| log_tick_label(*v))
            .y_label_formatter(&|v| format!("{:.0}%", 100.0 * v))
            .label_style(("sans-serif", 14))
            .draw()?;
        for (i, (label, points)) in settings.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(
                    points.iter().map(|p| (p.0, p.1)),
                    c.stroke_width(2),
                ))?
                .label(label.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
            chart.draw_series(points.iter().map(|&(x, y, se)| {
                PathElement::new([(x, (y - se).max(0.0)), (x, y + se)], c.stroke_width(1))
            }))?;
            chart.draw_series(
                points
                    .iter()
                    .map(|&(x, y, _)| Circle::new((x, y), 3, c.filled())),
            )?;
        }
        chart
            .draw_series(LineSeries::new(mean.iter().copied(), BLACK.stroke_width(3)))?
            .label("mean of the four")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(3)));
        for (i, (name, level)) in levels.iter().enumerate() {
            let c = PALETTE[(7 + i) % PALETTE.len()];
            chart
                .draw_series(DashedLineSeries::new(
                    [(x0 / 1.3, *level), (x1 * 1.3, *level)],
                    8,
                    5,
                    c.stroke_width(2),
                ))?
                .label(format!("{name} (mean)"))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        root.present()?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::log_tick_label;

    #[test]
    fn a_log_axis_labels_one_two_and_five_times_powers_of_ten() {
        let labels: Vec<String> = [
            500.0, 600.0, 1000.0, 2000.0, 3000.0, 5000.0, 7000.0, 10000.0,
        ]
        .into_iter()
        .map(log_tick_label)
        .collect();
        assert_eq!(labels, ["500", "", "1000", "2000", "", "5000", "", "10000"]);
        assert_eq!(log_tick_label(0.0), "");
        assert_eq!(log_tick_label(f64::NAN), "");
    }
}

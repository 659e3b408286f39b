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

type DrawResult = std::result::Result<(), Box<dyn std::error::Error + Send + Sync + 'static>>;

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
    register_font();
    let words = bars.iter().any(|(l, _)| l.len() > 3);
    let result = if words {
        horizontal(path, title, value, bars)
    } else {
        vertical(path, title, category, value, bars)
    };
    result
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("cannot draw the chart {}", path.display()))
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

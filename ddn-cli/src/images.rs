//! Pictures: frames as PNG (the `image` crate) and top-down maps (plotters).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow};
use ddn_sim_bridge::house::Support;
use ddn_sim_bridge::{Frame, House, Pose, RoomType};
use image::{GrayImage, RgbImage};
use plotters::prelude::*;

/// Depth shown as grey: 0 m white, this far and beyond black.
const DEPTH_RANGE_M: f32 = 6.0;

/// A colour per instance id for segmentation pictures (0 is black).
fn id_color(id: u16) -> [u8; 3] {
    if id == 0 {
        return [0, 0, 0];
    }
    let h = (id as u32).wrapping_mul(2_654_435_761);
    [
        (h >> 24) as u8 | 0x20,
        (h >> 16) as u8 | 0x20,
        (h >> 8) as u8 | 0x20,
    ]
}

/// Writes `<tag>_rgb.png`, `<tag>_depth.png` and `<tag>_seg.png`.
pub fn write_frame(dir: &Path, tag: &str, frame: &Frame) -> Result<Vec<PathBuf>> {
    let (w, h) = (frame.width, frame.height);
    let rgb = RgbImage::from_raw(w, h, frame.rgb.clone())
        .ok_or_else(|| anyhow!("frame buffer has the wrong size"))?;
    let depth = GrayImage::from_fn(w, h, |x, y| {
        let d = frame.depth[(y * w + x) as usize];
        let v = if d.is_finite() {
            255.0 * (1.0 - (d / DEPTH_RANGE_M).clamp(0.0, 1.0))
        } else {
            0.0
        };
        image::Luma([v as u8])
    });
    let seg = RgbImage::from_fn(w, h, |x, y| {
        image::Rgb(id_color(frame.ids[(y * w + x) as usize]))
    });
    let mut out = Vec::new();
    for (name, save) in [
        (
            "rgb",
            Box::new(move |p: &Path| rgb.save(p)) as Box<dyn Fn(&Path) -> image::ImageResult<()>>,
        ),
        ("depth", Box::new(move |p: &Path| depth.save(p))),
        ("seg", Box::new(move |p: &Path| seg.save(p))),
    ] {
        let path = dir.join(format!("{tag}_{name}.png"));
        save(&path).with_context(|| format!("cannot write {}", path.display()))?;
        out.push(path);
    }
    Ok(out)
}

/// Writes a frame's RGB as PNG.
pub fn write_rgb(path: &Path, frame: &Frame) -> Result<()> {
    let img = RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())
        .ok_or_else(|| anyhow!("frame buffer has the wrong size"))?;
    img.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Writes frames as an animated GIF, 4 frames per second.
pub fn write_gif(path: &Path, frames: &[std::sync::Arc<Frame>]) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    let file =
        std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)?;
    for f in frames {
        let rgba: Vec<u8> = f
            .rgb
            .chunks_exact(3)
            .flat_map(|p| [p[0], p[1], p[2], 255])
            .collect();
        let img = image::RgbaImage::from_raw(f.width, f.height, rgba)
            .ok_or_else(|| anyhow!("frame buffer has the wrong size"))?;
        let frame = image::Frame::from_parts(img, 0, 0, image::Delay::from_numer_denom_ms(250, 1));
        enc.encode_frame(frame)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn room_color(t: RoomType) -> RGBColor {
    match t {
        RoomType::Kitchen => RGBColor(250, 236, 200),
        RoomType::LivingRoom => RGBColor(214, 234, 248),
        RoomType::Bedroom => RGBColor(232, 218, 239),
        RoomType::Bathroom => RGBColor(209, 242, 235),
    }
}

/// A top-down map: rooms coloured by type, walls (door openings left open), objects as
/// footprints with their type names, agent poses as arrows and an optional path.
pub fn top_down(path: &Path, house: &House, agents: &[Pose], trail: &[[f32; 2]]) -> Result<()> {
    let [x0, z0, x1, z1] = house.bounds();
    let scale = 900.0 / (x1 - x0).max(z1 - z0).max(1.0);
    let (w, h) = (
        ((x1 - x0) * scale) as u32 + 60,
        ((z1 - z0) * scale) as u32 + 60,
    );
    let to_px = |p: [f32; 2]| -> (i32, i32) {
        (
            30 + ((p[0] - x0) * scale) as i32,
            30 + ((z1 - p[1]) * scale) as i32,
        )
    };
    crate::plots::atomic_png(path, "map", |tmp| {
        let root = BitMapBackend::new(tmp, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        for r in &house.rooms {
            let pts: Vec<(i32, i32)> = r.polygon.iter().map(|p| to_px(*p)).collect();
            root.draw(&Polygon::new(pts, room_color(r.room_type).filled()))?;
        }
        for r in &house.rooms {
            let n = r.polygon.len() as f32;
            let c = [
                r.polygon.iter().map(|p| p[0]).sum::<f32>() / n,
                r.polygon.iter().map(|p| p[1]).sum::<f32>() / n,
            ];
            let (px, py) = to_px(c);
            root.draw(&Text::new(
                r.room_type.name(),
                (px - 30, py - 8),
                ("sans-serif", 16)
                    .into_font()
                    .color(&RGBColor(120, 120, 120)),
            ))?;
        }
        for o in &house.objects {
            if o.support == Support::On {
                continue;
            }
            let c = o.footprint().corners();
            let pts: Vec<(i32, i32)> = c.iter().map(|p| to_px(*p)).collect();
            let color = match o.support {
                Support::Structure => RGBColor(170, 120, 60),
                Support::Wall => RGBColor(90, 90, 160),
                _ => RGBColor(150, 150, 150),
            };
            root.draw(&Polygon::new(pts.clone(), color.mix(0.55).filled()))?;
            let mut ring = pts.clone();
            ring.push(pts[0]);
            root.draw(&PathElement::new(ring, color.stroke_width(1)))?;
        }
        for wall in &house.walls {
            for (a, b) in wall.blocking_segments() {
                root.draw(&PathElement::new(
                    vec![to_px(a), to_px(b)],
                    BLACK.stroke_width(3),
                ))?;
            }
        }
        // Labels after walls so they stay readable; small objects listed under their parent.
        for o in &house.objects {
            if o.support == Support::On || o.support == Support::Structure {
                continue;
            }
            let (px, py) = to_px(o.planar());
            root.draw(&Text::new(
                o.object_type.as_str(),
                (px - 20, py - 5),
                ("sans-serif", 11).into_font().color(&BLACK),
            ))?;
        }
        if trail.len() > 1 {
            let pts: Vec<(i32, i32)> = trail.iter().map(|p| to_px(*p)).collect();
            root.draw(&PathElement::new(
                pts,
                RGBColor(220, 40, 40).stroke_width(2),
            ))?;
        }
        for a in agents {
            let (s, c) = (a.yaw_deg() as f32).to_radians().sin_cos();
            let p = [a.x(), a.z()];
            let tip = to_px([p[0] + 0.35 * s, p[1] + 0.35 * c]);
            let l = to_px([p[0] - 0.15 * c - 0.1 * s, p[1] + 0.15 * s - 0.1 * c]);
            let r = to_px([p[0] + 0.15 * c - 0.1 * s, p[1] - 0.15 * s - 0.1 * c]);
            root.draw(&Polygon::new(
                vec![tip, l, r],
                RGBColor(220, 40, 40).filled(),
            ))?;
        }
        root.present()?;
        Ok(())
    })
}

/// Writes `image` as PNG with `boxes` drawn on it, each with its label above it.
pub fn boxes_png(
    path: &Path,
    image: &ddn_grounding::RgbImage,
    boxes: &[(ddn_metrics::BBox, String)],
) -> Result<()> {
    let (w, h) = (image.width(), image.height());
    let buf = draw_boxes(image.as_bytes().to_vec(), w, h, boxes)?;
    let img =
        RgbImage::from_raw(w, h, buf).ok_or_else(|| anyhow!("frame buffer has the wrong size"))?;
    let bytes = {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png)
            .with_context(|| format!("cannot encode {}", path.display()))?;
        out.into_inner()
    };
    ddn_dataset::io::write_atomic(path, &bytes)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// `boxes` drawn, labelled, into an RGB buffer of `w` × `h` pixels, coloured by their order.
pub fn draw_boxes(
    buf: Vec<u8>,
    w: u32,
    h: u32,
    boxes: &[(ddn_metrics::BBox, String)],
) -> Result<Vec<u8>> {
    let coloured: Vec<_> = boxes
        .iter()
        .enumerate()
        .map(|(i, (b, l))| {
            let c = [RED, BLUE, GREEN, MAGENTA, CYAN, YELLOW, BLACK, WHITE][i % 8];
            (*b, l.clone(), c)
        })
        .collect();
    draw_coloured_boxes(buf, w, h, &coloured, None)
}

/// `boxes` drawn in their colours, labelled, into an RGB buffer of `w` × `h` pixels, and
/// `caption` (if any) written on a white band along the bottom.
pub fn draw_coloured_boxes(
    mut buf: Vec<u8>,
    w: u32,
    h: u32,
    boxes: &[(ddn_metrics::BBox, String, RGBColor)],
    caption: Option<&str>,
) -> Result<Vec<u8>> {
    crate::plots::register_font();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        for (b, label, c) in boxes {
            let (x0, y0) = (b.x0 as i32, b.y0 as i32);
            let (x1, y1) = ((b.x1 as i32 - 1).max(x0), (b.y1 as i32 - 1).max(y0));
            root.draw(&Rectangle::new([(x0, y0), (x1, y1)], c.stroke_width(2)))
                .map_err(|e| anyhow!("{e}"))?;
            root.draw(&Text::new(
                label.clone(),
                (x0 + 2, (y0 - 12).max(0)),
                ("sans-serif", 11).into_font().color(c),
            ))
            .map_err(|e| anyhow!("{e}"))?;
        }
        if let Some(text) = caption {
            let band = 16 * text.lines().count() as i32 + 4;
            let (w, h) = (w as i32, h as i32);
            root.draw(&Rectangle::new([(0, h - band), (w, h)], WHITE.filled()))
                .map_err(|e| anyhow!("{e}"))?;
            for (i, line) in text.lines().enumerate() {
                root.draw(&Text::new(
                    line.to_owned(),
                    (3, h - band + 2 + 16 * i as i32),
                    ("sans-serif", 13).into_font().color(&BLACK),
                ))
                .map_err(|e| anyhow!("{e}"))?;
            }
        }
        root.present().map_err(|e| anyhow!("{e}"))?;
    }
    Ok(buf)
}

/// Writes RGB tiles of `w` × `h` pixels as one PNG, `cols` to a row, atomically.
pub fn sheet_png(path: &Path, tiles: &[Vec<u8>], w: u32, h: u32, cols: u32) -> Result<()> {
    let cols = cols.max(1);
    let rows = (tiles.len() as u32).div_ceil(cols).max(1);
    let mut sheet = RgbImage::new(w * cols, h * rows);
    for (i, t) in tiles.iter().enumerate() {
        let tile = RgbImage::from_raw(w, h, t.clone())
            .ok_or_else(|| anyhow!("a sheet tile has the wrong size"))?;
        let (cx, cy) = ((i as u32 % cols) * w, (i as u32 / cols) * h);
        image::imageops::replace(&mut sheet, &tile, i64::from(cx), i64::from(cy));
    }
    let mut out = std::io::Cursor::new(Vec::new());
    sheet
        .write_to(&mut out, image::ImageFormat::Png)
        .with_context(|| format!("cannot encode {}", path.display()))?;
    ddn_dataset::io::write_atomic(path, &out.into_inner())
        .with_context(|| format!("cannot write {}", path.display()))
}

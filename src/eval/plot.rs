//! PNG figures for the evaluation reports: PB-space maps, grouped bar charts, line charts and
//! contact sheets of camera images.
//!
//! Everything is rendered into an in-memory RGB buffer with `plotters` and encoded with `image`, so
//! the output depends only on the input: the same call writes the same bytes on every machine. Text
//! uses an embedded DejaVu Sans (registered through `plotters`' `ab_glyph` backend) because CI
//! machines may have neither system fonts nor fontconfig.
//!
//! Non-finite values (NaN, ±inf) never panic: points and line vertices are skipped (lines are
//! broken at them), bars with a non-finite mean are replaced by an "n/a" marker, and a non-finite
//! standard deviation just drops that bar's error bar. Input with nothing finite left to draw is an
//! error ([`PlotError::EmptyInput`]).

use std::fmt::Display;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ab_glyph::{point, Font, FontRef, ScaleFont};
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::{CompressionType, FilterType as PngFilter, PngEncoder};
use image::{ImageEncoder, RgbImage};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};
use plotters_backend::{BackendColor, BackendCoord, DrawingErrorKind};

/// DejaVu Sans, embedded so that text renders identically with or without system fonts.
static FONT_BYTES: &[u8] = include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/fonts/DejaVuSans.ttf"));

/// Family name under which the embedded font is registered; plotters' defaults also ask for it.
const FONT: &str = "sans-serif";

/// Default chart size: wide enough for ~8 groups of 5 bars, small enough to keep PNGs tiny.
pub const CHART_SIZE: (u32, u32) = (800, 560);

/// Side of the square each contact-sheet image is scaled into (the network input size).
pub const CELL_SIZE: u32 = 224;

/// Fixed qualitative palette (matplotlib "tab10"): distinguishable, and stable across figures so
/// a variant keeps its colour when it is given at the same series index.
pub const PALETTE: [RGBColor; 10] = [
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

const BACKGROUND: RGBColor = WHITE;
const TEXT: RGBColor = RGBColor(30, 30, 30);
const POINT: RGBColor = RGBColor(60, 60, 60);
const TITLE_H: u32 = 38;
const LEGEND_ROW_H: u32 = 22;
const LEGEND_GLYPH_W: i32 = 30;

// Contact-sheet layout; public through `contact_sheet_size` so callers and tests need not guess.
const SHEET_PAD: u32 = 10;
const SHEET_TITLE_H: u32 = 40;
const CAPTION_LINES: usize = 3;
const CAPTION_LINE_H: u32 = 17;
const CAPTION_H: u32 = CAPTION_LINES as u32 * CAPTION_LINE_H + 6;

/// Why a figure could not be written. Every variant names the output path.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Nothing (finite) to draw, e.g. no points at all or only NaNs.
    #[error("cannot plot {path}: {what}")]
    EmptyInput { path: PathBuf, what: String },
    /// Inconsistent arguments, e.g. a value table whose shape does not match the labels.
    #[error("cannot plot {path}: {what}")]
    InvalidInput { path: PathBuf, what: String },
    /// Creating the parent directory or writing the file failed.
    #[error("I/O error writing {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// plotters reported an error while rendering.
    #[error("drawing {path} failed: {message}")]
    Drawing { path: PathBuf, message: String },
    /// Encoding the rendered image failed.
    #[error("encoding {path} failed: {source}")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// The embedded font was rejected; indicates a corrupt `assets/fonts/DejaVuSans.ttf`.
    #[error("cannot plot {path}: embedded font assets/fonts/DejaVuSans.ttf could not be loaded")]
    Font { path: PathBuf },
}

/// A labelled point of a scatter, e.g. one trained parametric-bias vector after PCA.
#[derive(Debug, Clone, PartialEq)]
pub struct LabeledPoint {
    pub label: String,
    pub xy: [f64; 2],
}

/// A labelled path in the same plane as the points, e.g. the PB vector during recognition.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub label: String,
    pub points: Vec<[f64; 2]>,
}

/// Scatter of labelled points (e.g. PCA of trained parametric biases, labels like "E0-B1") plus
/// optional trajectories drawn as polylines with a start marker (hollow circle) and end marker
/// (filled), each with a legend entry. `axes` are the x and y axis labels (e.g. "PC1", "PC2").
///
/// Labels are placed beside their point, trying four positions so that neighbouring labels do
/// not overprint each other. The legend sits in a band above the plot so it never hides data.
pub fn pb_map_png(
    path: &Path,
    title: &str,
    axes: [&str; 2],
    points: &[LabeledPoint],
    trajectories: &[Trajectory],
) -> Result<(), PlotError> {
    let finite_pts: Vec<(&str, (f64, f64))> = points
        .iter()
        .filter(|p| p.xy.iter().all(|v| v.is_finite()))
        .map(|p| (p.label.as_str(), (p.xy[0], p.xy[1])))
        .collect();
    let traj_segments: Vec<Vec<Vec<(f64, f64)>>> =
        trajectories.iter().map(|t| finite_runs(t.points.iter().map(|p| (p[0], p[1])))).collect();
    let all_xy: Vec<(f64, f64)> =
        finite_pts.iter().map(|p| p.1).chain(traj_segments.iter().flatten().flatten().copied()).collect();
    if all_xy.is_empty() {
        return Err(empty(path, "no finite points or trajectory vertices"));
    }
    let x_range = padded_range(all_xy.iter().map(|p| p.0), 0.08);
    let y_range = padded_range(all_xy.iter().map(|p| p.1), 0.08);

    let mut legend: Vec<LegendEntry> = trajectories
        .iter()
        .enumerate()
        .map(|(i, t)| LegendEntry { label: t.label.clone(), glyph: Glyph::Trajectory(color(i)) })
        .collect();
    if !legend.is_empty() {
        legend.push(LegendEntry { label: "○ start   ● end".to_string(), glyph: Glyph::None });
    }

    render_png(path, CHART_SIZE, |root| {
        let plot_area = draw_header(root, title, &legend)?;
        let mut chart = xy_chart(&plot_area, x_range, y_range, axes)?;

        for (i, segments) in traj_segments.iter().enumerate() {
            let c = color(i);
            for seg in segments {
                draw_polyline(&mut chart, seg, c)?;
            }
            let first = segments.first().and_then(|s| s.first());
            let last = segments.last().and_then(|s| s.last());
            if let (Some(&start), Some(&end)) = (first, last) {
                // White fill keeps the start marker hollow where the line runs underneath it.
                chart.draw_series([Circle::new(start, 6, WHITE.filled()), Circle::new(start, 6, c.stroke_width(2))])?;
                chart.draw_series([Circle::new(end, 5, c.filled())])?;
            }
        }

        chart.draw_series(finite_pts.iter().map(|p| Circle::new(p.1, 4, POINT.filled())))?;

        let style = font(13).color(&TEXT);
        let bounds = pixel_bounds(chart.plotting_area());
        let markers: Vec<Rect> = finite_pts
            .iter()
            .map(|p| {
                let (px, py) = chart.backend_coord(&p.1);
                Rect { x0: px - 5, y0: py - 5, x1: px + 5, y1: py + 5 }
            })
            .collect();
        let mut occupied = markers.clone();
        for (label, xy) in &finite_pts {
            if label.is_empty() {
                continue;
            }
            let (w, h) = root.estimate_text_size(label, &style)?;
            let (w, h) = (w as i32, h as i32);
            let (px, py) = chart.backend_coord(xy);
            let candidates = [
                (px + 7, py - h - 3),
                (px + 7, py + 3),
                (px - 7 - w, py - h - 3),
                (px - 7 - w, py + 3),
                (px - w / 2, py - h - 7),
                (px - w / 2, py + 7),
            ];
            let boxes = candidates.map(|(x, y)| Rect { x0: x, y0: y, x1: x + w, y1: y + h });
            let chosen = boxes
                .iter()
                .find(|b| b.inside(&bounds) && !occupied.iter().any(|o| o.overlaps(b)))
                .or_else(|| boxes.iter().find(|b| b.inside(&bounds)))
                .copied()
                .unwrap_or(boxes[0]);
            occupied.push(chosen);
            root.draw(&Text::new(label.to_string(), (chosen.x0, chosen.y0), style.clone()))?;
        }
        Ok(())
    })
}

/// One bar of [`interval_bars_png`]: its height, the ends of its whisker (non-finite: none),
/// and dots drawn over it (e.g. each seed's mean).
#[derive(Debug, Clone)]
pub struct IntervalBar {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
    pub dots: Vec<f64>,
}

/// Grouped bar chart with error bars: one group per `groups` entry (e.g. state "E0-B1"), one bar
/// per `series` entry within each group (e.g. variant "PB+ST", "ST", "PB", "None", "random"), with
/// `values[g][s] = (mean, std)`. The y axis starts at 0 (lower only if a mean is negative).
///
/// A bar whose mean is not finite is drawn as a grey "n/a" above the baseline instead of a bar; a
/// non-finite std omits only the error bar; a negative std is treated as its absolute value.
pub fn grouped_bars_png(
    path: &Path,
    title: &str,
    y_label: &str,
    groups: &[String],
    series: &[String],
    values: &[Vec<(f64, f64)>],
) -> Result<(), PlotError> {
    let bars: Vec<Vec<IntervalBar>> = values
        .iter()
        .map(|row| {
            row.iter()
                .map(|&(mean, std)| {
                    let sd = clean_std(std).unwrap_or(f64::NAN);
                    IntervalBar { mean, lo: mean - sd, hi: mean + sd, dots: Vec::new() }
                })
                .collect()
        })
        .collect();
    interval_bars_png(path, title, y_label, groups, series, &bars)
}

/// Grouped bar chart whose whiskers run from `lo` to `hi` (an interval, not a symmetric spread),
/// with each bar's `dots` drawn over it; otherwise as [`grouped_bars_png`].
pub fn interval_bars_png(
    path: &Path,
    title: &str,
    y_label: &str,
    groups: &[String],
    series: &[String],
    values: &[Vec<IntervalBar>],
) -> Result<(), PlotError> {
    if groups.is_empty() || series.is_empty() {
        return Err(empty(path, "bar chart needs at least one group and one series"));
    }
    if values.len() != groups.len() {
        return Err(invalid(path, format!("{} value rows for {} groups", values.len(), groups.len())));
    }
    if let Some((g, row)) = values.iter().enumerate().find(|(_, r)| r.len() != series.len()) {
        let what = format!("group {:?} has {} values for {} series", groups[g], row.len(), series.len());
        return Err(invalid(path, what));
    }
    let bars: Vec<&IntervalBar> = values.iter().flatten().collect();
    if !bars.iter().any(|b| b.mean.is_finite()) {
        return Err(empty(path, "no finite bar values"));
    }
    let finite = |x: f64| x.is_finite().then_some(x);
    // The axis reaches every bar's top, whisker and dots; below 0 only for a negative bar
    // (its whisker included) or a negative dot.
    let live = || bars.iter().filter(|b| b.mean.is_finite());
    let dots = |b: &&IntervalBar| b.dots.clone().into_iter().filter(|d| d.is_finite());
    let top =
        live().flat_map(|b| [Some(b.mean), finite(b.hi)].into_iter().flatten().chain(dots(b))).fold(0.0_f64, f64::max);
    let bottom = live()
        .flat_map(|b| [Some(b.mean), finite(b.lo).filter(|_| b.mean < 0.0)].into_iter().flatten().chain(dots(b)))
        .fold(0.0_f64, f64::min);
    let (y0, y1) = if top - bottom > 0.0 {
        let span = top - bottom;
        (if bottom < 0.0 { bottom - 0.08 * span } else { 0.0 }, top + 0.08 * span)
    } else {
        (0.0, 1.0)
    };

    let legend: Vec<LegendEntry> =
        series.iter().enumerate().map(|(i, s)| LegendEntry { label: s.clone(), glyph: Glyph::Box(color(i)) }).collect();
    let n_groups = groups.len();
    let n_series = series.len();

    render_png(path, CHART_SIZE, |root| {
        let plot_area = draw_header(root, title, &legend)?;
        let mut chart = ChartBuilder::on(&plot_area)
            .margin(12)
            .margin_right(20)
            .x_label_area_size(34)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..n_groups as f64, y0..y1)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .x_label_formatter(&|_| String::new())
            .y_desc(y_label)
            .axis_desc_style(font(15).color(&TEXT))
            .label_style(font(13).color(&TEXT))
            .light_line_style(RGBColor(240, 240, 240))
            .bold_line_style(RGBColor(220, 220, 220))
            .y_labels(8)
            .draw()?;

        let slot = 0.8 / n_series as f64;
        // Vertical so that the marker fits the width of one bar even with many series.
        let na_style = font(12)
            .color(&RGBColor(80, 80, 80))
            .transform(FontTransform::Rotate270)
            .pos(Pos::new(HPos::Left, VPos::Center));
        for (g, row) in values.iter().enumerate() {
            for (s, bar) in row.iter().enumerate() {
                let mean = bar.mean;
                let x0 = g as f64 + 0.1 + s as f64 * slot;
                let x1 = x0 + slot * 0.92;
                let xc = (x0 + x1) / 2.0;
                if !mean.is_finite() {
                    let (px, py) = chart.backend_coord(&(xc, 0.0_f64.max(y0)));
                    root.draw(&Text::new("n/a", (px, py - 4), na_style.clone()))?;
                    continue;
                }
                let (lo, hi) = if mean < 0.0 { (mean, 0.0) } else { (0.0, mean) };
                chart.draw_series([Rectangle::new([(x0, lo), (x1, hi)], color(s).filled())])?;
                if let (Some(low), Some(high)) = (finite(bar.lo), finite(bar.hi)) {
                    if high > low {
                        let (low, high) = (low.max(y0), high.min(y1));
                        let cap = (x1 - x0) * 0.25;
                        let whisker = BLACK.stroke_width(1);
                        chart.draw_series([
                            PathElement::new(vec![(xc, low), (xc, high)], whisker),
                            PathElement::new(vec![(xc - cap, high), (xc + cap, high)], whisker),
                            PathElement::new(vec![(xc - cap, low), (xc + cap, low)], whisker),
                        ])?;
                    }
                }
                let dots = bar.dots.iter().filter(|d| d.is_finite());
                chart.draw_series(dots.map(|&d| Circle::new((xc, d), 2, POINT.filled())))?;
            }
        }

        // Group names are drawn by hand so that each sits exactly under its group; with many
        // groups they shrink, and below 10 px only every `step`-th name is shown to avoid overlap.
        let group_px = chart.backend_coord(&(1.0, y0)).0 - chart.backend_coord(&(0.0, y0)).0;
        let widest_at = |size: u32| -> Result<i32, DrawErr> {
            let mut widest = 0;
            for g in groups {
                widest = widest.max(root.estimate_text_size(g, &font(size))?.0 as i32);
            }
            Ok(widest)
        };
        let mut size = 14;
        let mut widest = widest_at(size)?;
        while size > 10 && widest > group_px - 4 {
            size -= 1;
            widest = widest_at(size)?;
        }
        let step = ((widest + 8) as f64 / group_px.max(1) as f64).ceil().max(1.0) as usize;
        let label_style = font(size).color(&TEXT).pos(Pos::new(HPos::Center, VPos::Top));
        for (g, name) in groups.iter().enumerate().step_by(step) {
            let (px, py) = chart.backend_coord(&(g as f64 + 0.5, y0));
            root.draw(&Text::new(name.clone(), (px, py + 8), label_style.clone()))?;
        }
        Ok(())
    })
}

/// Line chart of several `(x, y)` series with a legend (e.g. distance of p to a target over
/// time). Vertices with a non-finite coordinate break the line; short series also get markers
/// so single-sample series stay visible.
pub fn line_chart_png(
    path: &Path,
    title: &str,
    axes: [&str; 2],
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<(), PlotError> {
    let runs: Vec<Vec<Vec<(f64, f64)>>> = series.iter().map(|(_, pts)| finite_runs(pts.iter().copied())).collect();
    let all: Vec<(f64, f64)> = runs.iter().flatten().flatten().copied().collect();
    if all.is_empty() {
        return Err(empty(path, "no series with finite points"));
    }
    let x_range = padded_range(all.iter().map(|p| p.0), 0.03);
    let y_range = padded_range(all.iter().map(|p| p.1), 0.06);
    let legend: Vec<LegendEntry> = series
        .iter()
        .enumerate()
        .map(|(i, (name, _))| LegendEntry { label: name.clone(), glyph: Glyph::Line(color(i)) })
        .collect();

    render_png(path, CHART_SIZE, |root| {
        let plot_area = draw_header(root, title, &legend)?;
        let mut chart = xy_chart(&plot_area, x_range, y_range, axes)?;
        for (i, segments) in runs.iter().enumerate() {
            let c = color(i);
            let n: usize = segments.iter().map(Vec::len).sum();
            for seg in segments {
                draw_polyline(&mut chart, seg, c)?;
                if n <= 40 {
                    chart.draw_series(seg.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
                }
            }
        }
        Ok(())
    })
}

/// Pixel size of the sheet [`contact_sheet_png`] writes for `n` cells; `columns` is clamped to
/// `1..=n` so a short list does not leave a wide empty sheet.
pub fn contact_sheet_size(n: usize, columns: usize, has_title: bool) -> (u32, u32) {
    let cols = columns.clamp(1, n.max(1)) as u32;
    let rows = n.div_ceil(cols as usize).max(1) as u32;
    let w = SHEET_PAD + cols * (CELL_SIZE + SHEET_PAD);
    let title_h = if has_title { SHEET_TITLE_H } else { 0 };
    let h = title_h + SHEET_PAD + rows * (CELL_SIZE + CAPTION_H + SHEET_PAD);
    (w, h)
}

/// Contact sheet: images in a grid of `columns`, each scaled (aspect preserved, centred) into a
/// [`CELL_SIZE`]² cell with its caption below, wrapped onto up to three lines and shrunk or
/// ellipsised if still too long. `title` goes on top unless empty.
///
/// Photographs compress poorly as PNG; a path ending in `.jpg`/`.jpeg` writes a JPEG instead.
pub fn contact_sheet_png(
    path: &Path,
    title: &str,
    cells: &[(String, RgbImage)],
    columns: usize,
) -> Result<(), PlotError> {
    if cells.is_empty() {
        return Err(empty(path, "contact sheet needs at least one image"));
    }
    if columns == 0 {
        return Err(invalid(path, "contact sheet needs at least one column".to_string()));
    }
    if let Some((caption, _)) = cells.iter().find(|(_, img)| img.width() == 0 || img.height() == 0) {
        return Err(invalid(path, format!("image {caption:?} has zero size")));
    }
    ensure_font(path)?;
    let has_title = !title.is_empty();
    let (w, h) = contact_sheet_size(cells.len(), columns, has_title);
    let cols = columns.clamp(1, cells.len());
    let top = if has_title { SHEET_TITLE_H } else { 0 } + SHEET_PAD;
    let origin = |i: usize| -> (u32, u32) {
        let (c, r) = ((i % cols) as u32, (i / cols) as u32);
        (SHEET_PAD + c * (CELL_SIZE + SHEET_PAD), top + r * (CELL_SIZE + CAPTION_H + SHEET_PAD))
    };

    let mut sheet = RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    for (i, (_, img)) in cells.iter().enumerate() {
        let (ox, oy) = origin(i);
        let cell_bg = RgbImage::from_pixel(CELL_SIZE, CELL_SIZE, image::Rgb([235, 235, 235]));
        image::imageops::replace(&mut sheet, &cell_bg, ox.into(), oy.into());
        let scale = (CELL_SIZE as f64 / img.width() as f64).min(CELL_SIZE as f64 / img.height() as f64);
        let sw = ((img.width() as f64 * scale).round() as u32).clamp(1, CELL_SIZE);
        let sh = ((img.height() as f64 * scale).round() as u32).clamp(1, CELL_SIZE);
        let scaled = if (sw, sh) == img.dimensions() {
            img.clone()
        } else {
            image::imageops::resize(img, sw, sh, image::imageops::FilterType::Triangle)
        };
        let (dx, dy) = ((CELL_SIZE - sw) / 2, (CELL_SIZE - sh) / 2);
        image::imageops::replace(&mut sheet, &scaled, (ox + dx).into(), (oy + dy).into());
    }

    let mut buf = sheet.into_raw();
    {
        let root = Canvas(BitMapBackend::with_buffer(&mut buf, (w, h))).into_drawing_area();
        let draw = || -> Result<(), DrawErr> {
            if has_title {
                let style = font(20).color(&TEXT).pos(Pos::new(HPos::Center, VPos::Center));
                root.draw(&Text::new(title.to_string(), (w as i32 / 2, SHEET_TITLE_H as i32 / 2 + 4), style))?;
            }
            for (i, (caption, _)) in cells.iter().enumerate() {
                let (ox, oy) = origin(i);
                let (size, lines) = fit_caption(&root, caption, CELL_SIZE as i32 - 4)?;
                let style = font(size).color(&TEXT).pos(Pos::new(HPos::Center, VPos::Top));
                for (l, line) in lines.iter().enumerate() {
                    let x = (ox + CELL_SIZE / 2) as i32;
                    let y = (oy + CELL_SIZE + 4) as i32 + l as i32 * CAPTION_LINE_H as i32;
                    root.draw(&Text::new(line.clone(), (x, y), style.clone()))?;
                }
            }
            root.present()?;
            Ok(())
        };
        draw().at(path)?;
    }
    let sheet = RgbImage::from_raw(w, h, buf).ok_or_else(|| PlotError::Drawing {
        path: path.to_path_buf(),
        message: "rendered buffer has the wrong size".to_string(),
    })?;
    save_rgb(path, &sheet)
}

/// Errors inside a render closure; turned into [`PlotError::Drawing`] with the path afterwards.
type DrawErr = Box<dyn std::error::Error>;
type Area<'a> = DrawingArea<Canvas<'a>, Shift>;

#[derive(Clone, Copy, Debug, PartialEq)]
struct Rect {
    x0: i32,
    y0: i32,
    x1: i32,
    y1: i32,
}

impl Rect {
    fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.y0 < o.y1 && o.y0 < self.y1
    }

    fn inside(&self, o: &Rect) -> bool {
        self.x0 >= o.x0 && self.y0 >= o.y0 && self.x1 <= o.x1 && self.y1 <= o.y1
    }
}

enum Glyph {
    Box(RGBColor),
    Line(RGBColor),
    Trajectory(RGBColor),
    None,
}

struct LegendEntry {
    label: String,
    glyph: Glyph,
}

trait AtPath<T> {
    fn at(self, path: &Path) -> Result<T, PlotError>;
}

impl<T, E: Display> AtPath<T> for Result<T, E> {
    fn at(self, path: &Path) -> Result<T, PlotError> {
        self.map_err(|e| PlotError::Drawing { path: path.to_path_buf(), message: e.to_string() })
    }
}

fn empty(path: &Path, what: &str) -> PlotError {
    PlotError::EmptyInput { path: path.to_path_buf(), what: what.to_string() }
}

fn invalid(path: &Path, what: String) -> PlotError {
    PlotError::InvalidInput { path: path.to_path_buf(), what }
}

fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

fn font(size: u32) -> TextStyle<'static> {
    TextStyle::from((FONT, size).into_font())
}

fn clean_std(s: f64) -> Option<f64> {
    s.is_finite().then_some(s.abs())
}

/// The embedded font parsed for [`Canvas`]; `None` if the bytes are not a usable font.
fn font_ref() -> Option<&'static FontRef<'static>> {
    static FONT_REF: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT_REF.get_or_init(|| FontRef::try_from_slice(FONT_BYTES).ok()).as_ref()
}

/// Bitmap backend that draws text itself. plotters 0.3.7's `ab_glyph` renderer drops each
/// glyph's left side bearing, which makes narrow glyphs ("i", "-") stick to their left neighbour
/// and leaves gaps after them; everything else is delegated unchanged.
struct Canvas<'a>(BitMapBackend<'a>);

/// Cap height of DejaVu Sans relative to its ascent (1493 / 1901 font units); used to centre
/// capitals vertically in plotters' layout box so text lines up with ticks and legend glyphs.
const CAP_PER_ASCENT: f32 = 0.785;

impl<'a> DrawingBackend for Canvas<'a> {
    type ErrorType = <BitMapBackend<'a> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.0.get_size()
    }

    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.ensure_prepared()
    }

    fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.present()
    }

    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.draw_pixel(point, color)
    }

    fn draw_line<S: plotters_backend::BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.draw_line(from, to, style)
    }

    fn draw_rect<S: plotters_backend::BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.draw_rect(upper_left, bottom_right, style, fill)
    }

    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.blit_bitmap(pos, size, src)
    }

    fn draw_text<TStyle: plotters_backend::BackendTextStyle>(
        &mut self,
        text: &str,
        style: &TStyle,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let color = style.color();
        if color.alpha == 0.0 || text.is_empty() {
            return Ok(());
        }
        let Some(font) = font_ref() else {
            return Err(DrawingErrorKind::FontError("embedded font unavailable".into()));
        };
        // Anchor with plotters' own layout box so that text measured through
        // `estimate_text_size` lands where the caller expects.
        let ((min_x, min_y), (max_x, max_y)) =
            style.layout_box(text).map_err(|e| DrawingErrorKind::FontError(Box::new(e)))?;
        let (width, height) = (max_x - min_x, max_y - min_y);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0,
            HPos::Right => -width,
            HPos::Center => -width / 2,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0,
            VPos::Center => -height / 2,
            VPos::Bottom => -height,
        };
        let scaled = font.as_scaled(style.size() as f32);
        let baseline = (height as f32 + scaled.ascent() * CAP_PER_ASCENT) / 2.0;
        let trans = style.transform();
        let mut coverage: Vec<(i32, i32, f32)> = Vec::new();
        let mut pen = 0.0f32;
        let mut prev = None;
        for c in text.chars() {
            let id = scaled.glyph_id(c);
            if let Some(p) = prev {
                pen += scaled.kern(p, id);
            }
            prev = Some(id);
            let glyph = id.with_scale_and_position(scaled.scale(), point(pen, baseline));
            pen += scaled.h_advance(id);
            if let Some(outline) = font.outline_glyph(glyph) {
                let b = outline.px_bounds();
                outline.draw(|x, y, v| coverage.push((b.min.x as i32 + x as i32, b.min.y as i32 + y as i32, v)));
            }
        }
        for (x, y, v) in coverage {
            if v <= 0.0 {
                continue;
            }
            let (tx, ty) = trans.transform(x + dx, y + dy);
            let alpha = color.alpha * f64::from(v.min(1.0));
            self.0.draw_pixel((pos.0 + tx, pos.1 + ty), BackendColor { alpha, rgb: color.rgb })?;
        }
        Ok(())
    }
}

/// Registers the embedded font once per process; plotters' font table is global.
fn ensure_font(path: &Path) -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    if *REGISTERED.get_or_init(|| register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()) && font_ref().is_some() {
        Ok(())
    } else {
        Err(PlotError::Font { path: path.to_path_buf() })
    }
}

/// Splits a polyline into runs of consecutive finite vertices.
fn finite_runs(points: impl Iterator<Item = (f64, f64)>) -> Vec<Vec<(f64, f64)>> {
    let mut runs = vec![Vec::new()];
    for p in points {
        if p.0.is_finite() && p.1.is_finite() {
            runs.last_mut().expect("runs is never empty").push(p);
        } else if !runs.last().is_some_and(Vec::is_empty) {
            runs.push(Vec::new());
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

/// Range of the finite `values` widened by `margin` of its span; a zero span (one point, equal
/// values) gets a width proportional to the magnitude, or ±1 around zero, so axes never collapse.
fn padded_range(values: impl Iterator<Item = f64>, margin: f64) -> (f64, f64) {
    let (lo, hi) =
        values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if lo > hi {
        return (-1.0, 1.0);
    }
    let span = hi - lo;
    if span > f64::EPSILON * lo.abs().max(hi.abs()) && span.is_finite() {
        (lo - margin * span, hi + margin * span)
    } else {
        let half = if lo.abs() > 1e-12 { lo.abs() * 0.1 } else { 1.0 };
        (lo - half, hi + half)
    }
}

fn pixel_bounds<DB: DrawingBackend, CT: CoordTranslate>(area: &DrawingArea<DB, CT>) -> Rect {
    let (xr, yr) = area.get_pixel_range();
    Rect { x0: xr.start, y0: yr.start, x1: xr.end, y1: yr.end }
}

/// A chart with two continuous axes on the shared canvas.
type XyChart<'a, 'b> = ChartContext<
    'a,
    Canvas<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// The x–y chart both the PB map and the line chart draw on: the same margins, label
/// areas and mesh.
fn xy_chart<'a, 'b>(
    area: &'a Area<'b>,
    x: (f64, f64),
    y: (f64, f64),
    axes: [&str; 2],
) -> Result<XyChart<'a, 'b>, DrawErr> {
    let mut chart = ChartBuilder::on(area)
        .margin(12)
        .margin_right(24)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
    configure_mesh(&mut chart, axes[0], axes[1])?;
    Ok(chart)
}

/// A thick polyline drawn segment by segment: plotters joins a thick polyline's segments
/// with unlimited miters, which shoot far out of the chart at sharp turns (an oscillating
/// trajectory has many).
fn draw_polyline(chart: &mut XyChart<'_, '_>, points: &[(f64, f64)], c: RGBColor) -> Result<(), DrawErr> {
    chart.draw_series(points.windows(2).map(|w| PathElement::new(vec![w[0], w[1]], c.stroke_width(2))))?;
    Ok(())
}

fn configure_mesh(chart: &mut XyChart<'_, '_>, x_desc: &str, y_desc: &str) -> Result<(), DrawErr> {
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .axis_desc_style(font(15).color(&TEXT))
        .label_style(font(13).color(&TEXT))
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(220, 220, 220))
        .x_labels(8)
        .y_labels(8)
        .draw()?;
    Ok(())
}

/// Draws the title and a legend band (flowed into centred rows) on top of `root` and returns the
/// area left for the chart. Keeping the legend outside the plot means it never hides data.
fn draw_header<'a>(root: &Area<'a>, title: &str, legend: &[LegendEntry]) -> Result<Area<'a>, DrawErr> {
    let (w, _) = root.dim_in_pixel();
    let mut top = 6;
    if !title.is_empty() {
        let style = font(20).color(&TEXT).pos(Pos::new(HPos::Center, VPos::Center));
        root.draw(&Text::new(title.to_string(), (w as i32 / 2, TITLE_H as i32 / 2 + 2), style))?;
        top = TITLE_H;
    }
    if legend.is_empty() {
        return Ok(root.split_vertically(top).1);
    }

    let style = font(14).color(&TEXT);
    let mut widths = Vec::with_capacity(legend.len());
    for e in legend {
        let text_w = root.estimate_text_size(&e.label, &style)?.0 as i32;
        let glyph_w = if matches!(e.glyph, Glyph::None) { 0 } else { LEGEND_GLYPH_W + 6 };
        widths.push(glyph_w + text_w);
    }
    let gap = 22;
    let max_row = w as i32 - 40;
    let mut rows: Vec<Vec<usize>> = vec![Vec::new()];
    let mut row_w = 0;
    for (i, &ew) in widths.iter().enumerate() {
        let needed = if row_w == 0 { ew } else { row_w + gap + ew };
        if needed > max_row && row_w > 0 {
            rows.push(vec![i]);
            row_w = ew;
        } else {
            rows.last_mut().expect("rows is never empty").push(i);
            row_w = needed;
        }
    }

    for (r, row) in rows.iter().enumerate() {
        let total: i32 = row.iter().map(|&i| widths[i]).sum::<i32>() + gap * (row.len() as i32 - 1);
        let mut x = (w as i32 - total) / 2;
        let yc = (top + r as u32 * LEGEND_ROW_H + LEGEND_ROW_H / 2) as i32;
        for &i in row {
            let e = &legend[i];
            let mut tx = x + LEGEND_GLYPH_W + 6;
            match e.glyph {
                Glyph::Box(c) => {
                    root.draw(&Rectangle::new([(x + 6, yc - 7), (x + 24, yc + 7)], c.filled()))?;
                }
                Glyph::Line(c) => {
                    root.draw(&PathElement::new(vec![(x, yc), (x + LEGEND_GLYPH_W, yc)], c.stroke_width(2)))?;
                }
                Glyph::Trajectory(c) => {
                    root.draw(&PathElement::new(vec![(x + 4, yc), (x + LEGEND_GLYPH_W - 4, yc)], c.stroke_width(2)))?;
                    root.draw(&Circle::new((x + 4, yc), 4, WHITE.filled()))?;
                    root.draw(&Circle::new((x + 4, yc), 4, c.stroke_width(1)))?;
                    root.draw(&Circle::new((x + LEGEND_GLYPH_W - 4, yc), 4, c.filled()))?;
                }
                Glyph::None => tx = x,
            }
            let text_style = style.clone().pos(Pos::new(HPos::Left, VPos::Center));
            root.draw(&Text::new(e.label.clone(), (tx, yc), text_style))?;
            x += widths[i] + gap;
        }
    }
    Ok(root.split_vertically(top + rows.len() as u32 * LEGEND_ROW_H + 4).1)
}

/// Greedy word wrap of `caption` into at most [`CAPTION_LINES`] lines of `max_w` pixels, trying
/// smaller fonts before cutting the last line with an ellipsis.
fn fit_caption(root: &Area<'_>, caption: &str, max_w: i32) -> Result<(u32, Vec<String>), DrawErr> {
    // A number stays on the line of its unit ("32 mm"), so glue it to the following word.
    let mut words: Vec<String> = Vec::new();
    let mut glue = false;
    for word in caption.split_whitespace() {
        match words.last_mut() {
            Some(prev) if glue => *prev = format!("{prev} {word}"),
            _ => words.push(word.to_string()),
        }
        glue =
            word.chars().any(|c| c.is_ascii_digit()) && word.chars().all(|c| c.is_ascii_digit() || ".,+-−".contains(c));
    }
    let mut last = (10, Vec::new());
    for size in [14, 13, 12, 11, 10] {
        let style = font(size);
        let measure = |s: &str| root.estimate_text_size(s, &style).map(|d| d.0 as i32);
        let mut lines: Vec<String> = Vec::new();
        let mut cur = String::new();
        for word in &words {
            let candidate = if cur.is_empty() { word.clone() } else { format!("{cur} {word}") };
            if measure(&candidate)? <= max_w || cur.is_empty() {
                cur = candidate;
            } else {
                lines.push(std::mem::take(&mut cur));
                cur = word.clone();
            }
        }
        if !cur.is_empty() {
            lines.push(cur);
        }
        let fits = lines.len() <= CAPTION_LINES
            && lines.iter().try_fold(true, |ok, l| measure(l).map(|w| ok && w <= max_w))?;
        if fits {
            return Ok((size, lines));
        }
        last = (size, lines);
    }
    let (size, mut lines) = last;
    let style = font(size);
    let measure = |s: &str| root.estimate_text_size(s, &style).map(|d| d.0 as i32);
    let overflowed = lines.len() > CAPTION_LINES;
    lines.truncate(CAPTION_LINES);
    let n = lines.len();
    for (i, line) in lines.iter_mut().enumerate() {
        let needs_cut = measure(line)? > max_w || (i + 1 == n && overflowed);
        if needs_cut {
            let mut chars: Vec<char> = line.chars().collect();
            while !chars.is_empty() && measure(&format!("{}…", chars.iter().collect::<String>()))? > max_w {
                chars.pop();
            }
            *line = format!("{}…", chars.iter().collect::<String>());
        }
    }
    Ok((size, lines))
}

/// Renders with `draw` into a white RGB buffer of `size` and writes it to `path`.
fn render_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> Result<(), DrawErr>,
) -> Result<(), PlotError> {
    ensure_font(path)?;
    let mut buf = vec![255u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = Canvas(BitMapBackend::with_buffer(&mut buf, size)).into_drawing_area();
        root.fill(&BACKGROUND).at(path)?;
        draw(&root).at(path)?;
        root.present().at(path)?;
    }
    let img = RgbImage::from_raw(size.0, size.1, buf).ok_or_else(|| PlotError::Drawing {
        path: path.to_path_buf(),
        message: "rendered buffer has the wrong size".to_string(),
    })?;
    save_rgb(path, &img)
}

/// Writes `img` as PNG (best compression, so committed figures stay small) or, for a
/// `.jpg`/`.jpeg` path, as JPEG; creates missing parent directories.
fn save_rgb(path: &Path, img: &RgbImage) -> Result<(), PlotError> {
    let io_err = |source| PlotError::Io { path: path.to_path_buf(), source };
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).map_err(io_err)?;
    }
    let file = fs::File::create(path).map_err(io_err)?;
    let mut out = BufWriter::new(file);
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let encoded = match ext.as_deref() {
        Some("jpg" | "jpeg") => JpegEncoder::new_with_quality(&mut out, 90).write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        ),
        _ => PngEncoder::new_with_quality(&mut out, CompressionType::Best, PngFilter::Adaptive).write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        ),
    };
    encoded.map_err(|source| PlotError::Image { path: path.to_path_buf(), source })?;
    out.flush().map_err(io_err)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    /// Per-test directory, removed again when the test ends so runs leave nothing behind.
    struct TestDir(PathBuf);

    impl TestDir {
        fn join(&self, p: &str) -> PathBuf {
            self.0.join(p)
        }
    }

    impl Drop for TestDir {
        fn drop(&mut self) {
            let _ = fs::remove_dir_all(&self.0);
        }
    }

    fn out_dir(name: &str) -> TestDir {
        let dir = std::env::temp_dir().join(format!("gaze-plot-test-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        TestDir(dir)
    }

    fn load(path: &Path) -> RgbImage {
        image::open(path).expect("decodable image").to_rgb8()
    }

    fn distinct_colours(img: &RgbImage) -> usize {
        img.pixels().map(|p| p.0).collect::<HashSet<_>>().len()
    }

    fn count_colour(img: &RgbImage, c: RGBColor) -> usize {
        img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count()
    }

    fn non_white_fraction(img: &RgbImage) -> f64 {
        img.pixels().filter(|p| p.0 != [255, 255, 255]).count() as f64 / (img.width() * img.height()) as f64
    }

    /// Dark (text-coloured) pixels in a horizontal band, used to prove text was rasterised.
    fn dark_pixels_in_rows(img: &RgbImage, rows: std::ops::Range<u32>) -> usize {
        rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&v| v < 100))
            .count()
    }

    fn strings(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    fn sample_points() -> Vec<LabeledPoint> {
        ["E0-B0", "E0-B1", "E1-B0", "E1-B1"]
            .iter()
            .enumerate()
            .map(|(i, l)| LabeledPoint { label: l.to_string(), xy: [i as f64, (i * i) as f64 * 0.3] })
            .collect()
    }

    fn sample_trajectories() -> Vec<Trajectory> {
        vec![
            Trajectory { label: "run A".into(), points: vec![[0.5, 0.5], [1.0, 1.0], [2.0, 1.2], [2.9, 2.6]] },
            Trajectory { label: "run B".into(), points: vec![[1.5, 0.0], [f64::NAN, 1.0], [1.0, 0.2], [0.1, 0.1]] },
        ]
    }

    type BarInput = (Vec<String>, Vec<String>, Vec<Vec<(f64, f64)>>);

    fn sample_bars() -> BarInput {
        let groups = strings(&["E0-B0", "E0-B1", "E1-B0"]);
        let series = strings(&["PB+ST", "ST", "PB", "None", "random"]);
        let values =
            (0..3).map(|g| (0..5).map(|s| (5.0 + 3.0 * s as f64 + g as f64, 1.0 + 0.2 * s as f64)).collect()).collect();
        (groups, series, values)
    }

    #[test]
    fn pb_map_renders_points_trajectories_and_title() {
        let dir = out_dir("pb");
        let path = dir.join("nested/deeper/pb.png");
        pb_map_png(&path, "PB space", ["PC1", "PC2"], &sample_points(), &sample_trajectories()).unwrap();
        let img = load(&path);
        assert_eq!(img.dimensions(), CHART_SIZE);
        assert!(distinct_colours(&img) > 30, "too few colours: {}", distinct_colours(&img));
        assert!(non_white_fraction(&img) > 0.02);
        assert!(count_colour(&img, PALETTE[0]) > 100, "first trajectory colour missing");
        assert!(count_colour(&img, PALETTE[1]) > 100, "second trajectory colour missing");
        assert!(count_colour(&img, POINT) > 100, "point markers missing");
        assert!(dark_pixels_in_rows(&img, 0..TITLE_H) > 50, "title text not rendered");
        assert!(fs::metadata(&path).unwrap().len() < 100_000);
    }

    #[test]
    fn pb_map_handles_degenerate_and_non_finite_input() {
        let dir = out_dir("pb-degenerate");
        let one = [LabeledPoint { label: "only".into(), xy: [3.0, 3.0] }];
        pb_map_png(&dir.join("one.png"), "", ["a", "b"], &one, &[]).unwrap();
        assert_eq!(load(&dir.join("one.png")).dimensions(), CHART_SIZE);

        let same: Vec<LabeledPoint> = (0..5).map(|i| LabeledPoint { label: format!("p{i}"), xy: [0.0, 0.0] }).collect();
        pb_map_png(&dir.join("same.png"), "t", ["a", "b"], &same, &[]).unwrap();

        let mixed = [
            LabeledPoint { label: "nan".into(), xy: [f64::NAN, 1.0] },
            LabeledPoint { label: "inf".into(), xy: [1.0, f64::INFINITY] },
            LabeledPoint { label: "ok".into(), xy: [1.0, 2.0] },
        ];
        pb_map_png(&dir.join("mixed.png"), "t", ["a", "b"], &mixed, &[]).unwrap();
    }

    #[test]
    fn empty_or_all_nan_input_is_an_error_naming_the_path() {
        let dir = out_dir("empty");
        let path = dir.join("pb.png");
        let err = pb_map_png(&path, "t", ["a", "b"], &[], &[]).unwrap_err();
        assert!(matches!(err, PlotError::EmptyInput { .. }));
        assert!(err.to_string().contains("pb.png"), "{err}");
        assert!(!path.exists());

        let nan = [LabeledPoint { label: "x".into(), xy: [f64::NAN, f64::NAN] }];
        let nan_traj = [Trajectory { label: "t".into(), points: vec![[f64::NAN, 0.0]] }];
        assert!(matches!(pb_map_png(&path, "t", ["a", "b"], &nan, &nan_traj), Err(PlotError::EmptyInput { .. })));

        let lines = dir.join("lines.png");
        assert!(matches!(line_chart_png(&lines, "t", ["x", "y"], &[]), Err(PlotError::EmptyInput { .. })));
        let nan_series = vec![("s".to_string(), vec![(f64::NAN, 1.0)]), ("e".to_string(), vec![])];
        assert!(matches!(line_chart_png(&lines, "t", ["x", "y"], &nan_series), Err(PlotError::EmptyInput { .. })));

        let bars = dir.join("bars.png");
        assert!(matches!(grouped_bars_png(&bars, "t", "y", &[], &[], &[]), Err(PlotError::EmptyInput { .. })));
        let g = strings(&["g"]);
        let s = strings(&["s"]);
        let all_nan = vec![vec![(f64::NAN, 1.0)]];
        assert!(matches!(grouped_bars_png(&bars, "t", "y", &g, &s, &all_nan), Err(PlotError::EmptyInput { .. })));

        let sheet = dir.join("sheet.png");
        assert!(matches!(contact_sheet_png(&sheet, "t", &[], 3), Err(PlotError::EmptyInput { .. })));
    }

    #[test]
    fn inconsistent_input_is_rejected() {
        let dir = out_dir("invalid");
        let (groups, series, mut values) = sample_bars();
        values[1].pop();
        let err = grouped_bars_png(&dir.join("b.png"), "t", "y", &groups, &series, &values).unwrap_err();
        assert!(matches!(err, PlotError::InvalidInput { .. }), "{err}");
        let err = grouped_bars_png(&dir.join("b.png"), "t", "y", &groups, &series, &values[..2]).unwrap_err();
        assert!(matches!(err, PlotError::InvalidInput { .. }), "{err}");

        let cells = vec![("c".to_string(), RgbImage::new(4, 4))];
        let err = contact_sheet_png(&dir.join("s.png"), "t", &cells, 0).unwrap_err();
        assert!(matches!(err, PlotError::InvalidInput { .. }), "{err}");
        let zero = vec![("z".to_string(), RgbImage::new(0, 5))];
        let err = contact_sheet_png(&dir.join("s.png"), "t", &zero, 1).unwrap_err();
        assert!(matches!(err, PlotError::InvalidInput { .. }), "{err}");
    }

    #[test]
    fn bar_chart_shows_every_series_colour() {
        let dir = out_dir("bars");
        let path = dir.join("bars.png");
        let (groups, series, values) = sample_bars();
        grouped_bars_png(&path, "Error", "line-of-sight error [mm]", &groups, &series, &values).unwrap();
        let img = load(&path);
        assert_eq!(img.dimensions(), CHART_SIZE);
        for (i, name) in series.iter().enumerate() {
            assert!(count_colour(&img, PALETTE[i]) > 200, "series {name} colour missing");
        }
        assert!(count_colour(&img, PALETTE[5]) == 0, "unused palette colour present");
        assert!(dark_pixels_in_rows(&img, 0..TITLE_H) > 50, "title text not rendered");
        assert!(fs::metadata(&path).unwrap().len() < 100_000);
    }

    #[test]
    fn interval_bars_draw_their_dots_and_reach_them() {
        let dir = out_dir("interval-bars");
        let groups = strings(&["E0-B1"]);
        let series = strings(&["PB+ST", "ST"]);
        let bar = |dots: Vec<f64>| IntervalBar { mean: 10.0, lo: 8.0, hi: 12.0, dots };
        let plain = vec![vec![bar(Vec::new()), bar(Vec::new())]];
        interval_bars_png(&dir.join("plain.png"), "t", "mm", &groups, &series, &plain).unwrap();
        // A dot far above every bar: the axis must reach it, and it must be drawn.
        let dotted = vec![vec![bar(vec![9.0, 40.0]), bar(vec![11.0])]];
        interval_bars_png(&dir.join("dots.png"), "t", "mm", &groups, &series, &dotted).unwrap();
        let (plain, dots) = (load(&dir.join("plain.png")), load(&dir.join("dots.png")));
        // (text antialiasing has a few pixels of the dots' grey too)
        assert!(count_colour(&dots, POINT) > count_colour(&plain, POINT) + 20, "the seeds' dots are drawn");
        // The axis grew to the dot at 40, so the bars (mean 10) are drawn shorter.
        assert!(count_colour(&dots, PALETTE[0]) * 2 < count_colour(&plain, PALETTE[0]));
    }

    #[test]
    fn bar_chart_tolerates_nan_and_degenerate_values() {
        let dir = out_dir("bars-nan");
        let groups = strings(&["a", "b"]);
        let series = strings(&["x", "y"]);
        let values = vec![vec![(f64::NAN, 1.0), (2.0, f64::NAN)], vec![(3.0, -1.0), (f64::INFINITY, 0.0)]];
        grouped_bars_png(&dir.join("nan.png"), "t", "y", &groups, &series, &values).unwrap();
        let img = load(&dir.join("nan.png"));
        assert!(count_colour(&img, PALETTE[0]) > 200 && count_colour(&img, PALETTE[1]) > 200);

        let zeros = vec![vec![(0.0, 0.0), (0.0, 0.0)], vec![(0.0, 0.0), (0.0, 0.0)]];
        grouped_bars_png(&dir.join("zeros.png"), "t", "y", &groups, &series, &zeros).unwrap();
        let negative = vec![vec![(-2.0, 0.5), (1.0, 0.5)], vec![(-1.0, 0.1), (-3.0, 1.0)]];
        grouped_bars_png(&dir.join("neg.png"), "t", "y", &groups, &series, &negative).unwrap();
        let many_groups: Vec<String> = (0..30).map(|i| format!("E{i}-B{i}")).collect();
        let many_values = vec![vec![(1.0, 0.1), (2.0, 0.2)]; 30];
        grouped_bars_png(&dir.join("many.png"), "t", "y", &many_groups, &series, &many_values).unwrap();
    }

    #[test]
    fn line_chart_renders_series_and_breaks_at_nan() {
        let dir = out_dir("lines");
        let series = vec![
            ("a".to_string(), (0..50).map(|i| (i as f64, (i as f64).sqrt())).collect()),
            ("b".to_string(), vec![(0.0, 1.0), (1.0, f64::NAN), (2.0, 2.0), (3.0, 1.5)]),
            ("single".to_string(), vec![(4.0, 4.0)]),
        ];
        let path = dir.join("lines.png");
        line_chart_png(&path, "Distance", ["t [s]", "d [mm]"], &series).unwrap();
        let img = load(&path);
        assert_eq!(img.dimensions(), CHART_SIZE);
        for (i, &c) in PALETTE.iter().enumerate().take(3) {
            assert!(count_colour(&img, c) > 20, "series {i} colour missing");
        }
        assert!(distinct_colours(&img) > 30);
        assert!(fs::metadata(&path).unwrap().len() < 100_000);

        let flat = vec![("flat".to_string(), vec![(1.0, 5.0), (1.0, 5.0)])];
        line_chart_png(&dir.join("flat.png"), "", ["x", "y"], &flat).unwrap();
        assert_eq!(load(&dir.join("flat.png")).dimensions(), CHART_SIZE);
    }

    #[test]
    fn contact_sheet_layout_and_cell_contents() {
        let dir = out_dir("sheet");
        let path = dir.join("sheet.png");
        let red = RgbImage::from_pixel(64, 64, image::Rgb([255, 0, 0]));
        let blue_wide = RgbImage::from_pixel(448, 112, image::Rgb([0, 0, 255]));
        let green_tall = RgbImage::from_pixel(50, 300, image::Rgb([0, 200, 0]));
        let cells = vec![
            ("Where are the headphones? — 32 mm".to_string(), red),
            ("blue".to_string(), blue_wide),
            (
                "a very long caption that needs wrapping onto several lines and then some more words".to_string(),
                green_tall.clone(),
            ),
            ("x".to_string(), green_tall.clone()),
            ("y".to_string(), green_tall),
        ];
        contact_sheet_png(&path, "Sheet", &cells, 2).unwrap();
        let img = load(&path);
        let (w, h) = contact_sheet_size(5, 2, true);
        assert_eq!(img.dimensions(), (w, h));
        assert_eq!(w, SHEET_PAD + 2 * (CELL_SIZE + SHEET_PAD));
        assert_eq!(h, SHEET_TITLE_H + SHEET_PAD + 3 * (CELL_SIZE + CAPTION_H + SHEET_PAD));

        // Cell (0, 0): the red image is upscaled to fill the whole cell.
        let (x0, y0) = (SHEET_PAD, SHEET_TITLE_H + SHEET_PAD);
        for (dx, dy) in [(2, 2), (112, 112), (221, 221)] {
            assert_eq!(img.get_pixel(x0 + dx, y0 + dy).0, [255, 0, 0]);
        }
        // Cell (1, 0): the wide blue image is letterboxed: blue band in the middle, grey above.
        let x1 = SHEET_PAD + CELL_SIZE + SHEET_PAD;
        assert_eq!(img.get_pixel(x1 + 112, y0 + 112).0, [0, 0, 255]);
        assert_eq!(img.get_pixel(x1 + 112, y0 + 5).0, [235, 235, 235]);
        // Captions and the title are rasterised with the embedded font.
        assert!(dark_pixels_in_rows(&img, 0..SHEET_TITLE_H) > 30, "title missing");
        assert!(dark_pixels_in_rows(&img, y0 + CELL_SIZE..y0 + CELL_SIZE + CAPTION_H) > 50, "caption missing");
        // Sheet without title and more columns than cells: columns are clamped, no title band.
        let path2 = path.with_file_name("untitled.png");
        contact_sheet_png(&path2, "", &cells[..2], 5).unwrap();
        assert_eq!(load(&path2).dimensions(), contact_sheet_size(2, 2, false));
    }

    #[test]
    fn contact_sheet_can_write_jpeg() {
        let dir = out_dir("sheet-jpeg");
        let path = dir.join("sheet.jpg");
        let cells = vec![("c".to_string(), RgbImage::from_pixel(30, 30, image::Rgb([10, 20, 30])))];
        contact_sheet_png(&path, "t", &cells, 1).unwrap();
        let bytes = fs::read(&path).unwrap();
        assert_eq!(image::guess_format(&bytes).unwrap(), image::ImageFormat::Jpeg);
    }

    #[test]
    fn rendering_is_deterministic() {
        let dir = out_dir("determinism");
        let (groups, series, values) = sample_bars();
        let render_all = |sub: &str| -> Vec<Vec<u8>> {
            let d = dir.join(sub);
            pb_map_png(&d.join("pb.png"), "PB", ["PC1", "PC2"], &sample_points(), &sample_trajectories()).unwrap();
            grouped_bars_png(&d.join("bars.png"), "B", "y", &groups, &series, &values).unwrap();
            let lines = vec![("s".to_string(), vec![(0.0, 1.0), (1.0, 0.5)])];
            line_chart_png(&d.join("lines.png"), "L", ["x", "y"], &lines).unwrap();
            let cells = vec![("cap".to_string(), RgbImage::from_fn(40, 30, |x, y| image::Rgb([x as u8, y as u8, 7])))];
            contact_sheet_png(&d.join("sheet.png"), "S", &cells, 1).unwrap();
            ["pb.png", "bars.png", "lines.png", "sheet.png"].iter().map(|f| fs::read(d.join(f)).unwrap()).collect()
        };
        assert_eq!(render_all("a"), render_all("b"));
    }

    #[test]
    fn captions_wrap_within_the_cell() {
        ensure_font(Path::new("test")).unwrap();
        let (w, h) = (300u32, 100u32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        let root = Canvas(BitMapBackend::with_buffer(&mut buf, (w, h))).into_drawing_area();
        let max_w = CELL_SIZE as i32 - 4;
        for caption in [
            "short",
            "Where are the headphones? — 32 mm",
            "Where is the remote control lying on the sofa next to the cushion by the window today? — 118 mm",
            "Averyveryveryveryveryveryveryveryveryveryveryveryverylongwordwithoutanyspaces",
        ] {
            let (size, lines) = fit_caption(&root, caption, max_w).unwrap();
            assert!((1..=CAPTION_LINES).contains(&lines.len()), "{caption}: {lines:?}");
            for line in &lines {
                let lw = root.estimate_text_size(line, &font(size)).unwrap().0 as i32;
                assert!(lw <= max_w, "{caption}: line {line:?} is {lw}px");
            }
        }
        let (_, lines) = fit_caption(&root, "Where are the headphones? — 32 mm", max_w).unwrap();
        assert!(lines.iter().any(|l| l.contains("32 mm")), "number split from unit: {lines:?}");
    }

    #[test]
    fn padded_range_never_degenerates() {
        let (lo, hi) = padded_range([1.0, 2.0].into_iter(), 0.1);
        assert!((lo - 0.9).abs() < 1e-12 && (hi - 2.1).abs() < 1e-12);
        for vals in [vec![0.0], vec![5.0, 5.0], vec![-1e9], vec![], vec![f64::NAN, f64::INFINITY]] {
            let (lo, hi) = padded_range(vals.into_iter(), 0.1);
            assert!(lo.is_finite() && hi.is_finite() && hi > lo, "{lo}..{hi}");
        }
    }

    #[test]
    fn finite_runs_split_at_non_finite_vertices() {
        let pts = [(0.0, 0.0), (1.0, f64::NAN), (2.0, 2.0), (3.0, 3.0), (f64::INFINITY, 0.0)];
        assert_eq!(finite_runs(pts.into_iter()), vec![vec![(0.0, 0.0)], vec![(2.0, 2.0), (3.0, 3.0)]]);
        assert!(finite_runs(std::iter::empty()).is_empty());
    }

    /// A sharply zigzagging trajectory (an oscillating online update) stays inside the
    /// plot: no pixel of its colour in the left margin, where the y-axis labels are.
    #[test]
    fn zigzag_trajectory_stays_inside_the_plot() {
        let dir = out_dir("zigzag");
        let path = dir.join("zig.png");
        let zig: Vec<[f64; 2]> = (0..300)
            .map(|i| if i % 2 == 0 { [0.0, 0.0 + 1e-4 * i as f64] } else { [1.0, 1.0 - 1e-4 * i as f64] })
            .collect();
        let traj = [Trajectory { label: "zig".into(), points: zig }];
        pb_map_png(&path, "zigzag", ["x", "y"], &sample_points()[..1], &traj).unwrap();
        let img = load(&path);
        let c = PALETTE[0];
        let outside = (0..img.height())
            .flat_map(|y| (0..40).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0 == [c.0, c.1, c.2])
            .count();
        assert_eq!(outside, 0, "the trajectory was drawn into the left margin");
        assert!(count_colour(&img, c) > 100, "the trajectory is drawn");
    }
}

//! Every figure of the command line, drawn with plotters: axes with ticks,
//! axis labels with units, titles and legends, as PNG or SVG (picked by the
//! output's extension).
//!
//! A figure is a plain value (panels of series, points or shapes) that
//! implements [`Figure`]; [`save`] draws it on the backend its file name asks
//! for. Text is rasterised from the font shipped in `cli/assets`
//! (DejaVu Sans, its licence beside it), so no system font is needed.
//!
//! # Layout
//! - [`Format`], [`Figure`], [`save`]: the output side (PNG through the
//!   `png` crate, SVG as text), written atomically.
//! - [`LineFigure`]: panels of curves (learning curves, sensitivity).
//! - [`ScatterFigure`]: square panels of points (Fig. 4's actions).
//! - [`ArenaFigure`]: top-down maps of the arena in arena units, with
//!   trajectories (Fig. 5, `render-obs`).
//! - [`GridFigure`]: 32 × 32 observation channels as heat maps.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, ensure, Context, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

/// The font every label is drawn in.
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
/// The family name figures ask for; [`register_font`] maps it to [`FONT`].
const FAMILY: &str = "sans-serif";

/// Colours of successive series (the common "tab10" cycle).
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

/// The colour of series `i`.
pub fn palette(i: usize) -> [u8; 3] {
    PALETTE[i % PALETTE.len()]
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// A drawing error as an `anyhow` error (plotters' errors are generic over
/// the backend and not always `'static`).
fn de<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("drawing the figure: {e}")
}

/// The file formats a figure can be written in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// A raster image (RGB, 8 bits per channel).
    Png,
    /// A vector image; text stays text.
    Svg,
}

impl Format {
    /// The file name extension of the format.
    pub fn extension(self) -> &'static str {
        match self {
            Self::Png => "png",
            Self::Svg => "svg",
        }
    }

    /// The format a file name asks for, by its extension.
    pub fn of(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("png") => Ok(Self::Png),
            Some("svg") => Ok(Self::Svg),
            _ => Err(anyhow!(
                "{}: a figure's file name must end in .png or .svg",
                path.display()
            )),
        }
    }
}

/// Something that can be drawn on any plotters backend.
pub trait Figure {
    /// Width and height in pixels.
    fn size(&self) -> (u32, u32);
    /// Draws the figure on `root` (already filled white).
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>;
}

/// Registers the shipped font under [`FAMILY`], once per process.
fn register_font() -> Result<()> {
    static OK: OnceLock<bool> = OnceLock::new();
    let ok =
        *OK.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    ensure!(
        ok,
        "the bundled font (cli/assets/DejaVuSans.ttf) does not parse"
    );
    Ok(())
}

/// The figure encoded in `format`.
pub fn render(fig: &impl Figure, format: Format) -> Result<Vec<u8>> {
    register_font()?;
    let (w, h) = fig.size();
    match format {
        Format::Png => {
            let mut buf = vec![255u8; w as usize * h as usize * 3];
            {
                let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
                fig.draw(&root)?;
                root.present().map_err(de)?;
            }
            let mut out = Vec::new();
            let mut enc = png::Encoder::new(&mut out, w, h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header()?.write_image_data(&buf)?;
            Ok(out)
        }
        Format::Svg => {
            let mut s = String::new();
            {
                let root = SVGBackend::with_string(&mut s, (w, h)).into_drawing_area();
                root.fill(&WHITE).map_err(de)?;
                fig.draw(&root)?;
                root.present().map_err(de)?;
            }
            Ok(s.into_bytes())
        }
    }
}

/// Draws `fig` into `out` (PNG or SVG by its extension), through a
/// temporary file of this process beside it, so that a failed run leaves
/// no half-written figure and two processes drawing the same figure do not
/// write into one temporary file.
pub fn save(fig: &impl Figure, out: &Path) -> Result<()> {
    let bytes = render(fig, Format::of(out)?)?;
    codimad_sim::files::replace_file(out, |tmp| std::fs::write(tmp, &bytes))
        .with_context(|| format!("writing {}", out.display()))
}

/// A tick label with as many decimals as the tick spacing `step` needs;
/// thousands and millions as `k` and `M` (the decimals counted in those
/// units, so that close ticks such as 57.5k and 58k stay apart).
pub fn fmt_tick(v: f64, step: f64) -> String {
    let a = v.abs().max(step.abs());
    let decimals = |step: f64| (-(step.abs().max(1e-12)).log10()).ceil().clamp(0.0, 4.0) as usize;
    if a >= 1e6 {
        let d = decimals(step / 1e6);
        format!("{:.d$}M", v / 1e6)
    } else if a >= 1e4 {
        let d = decimals(step / 1e3);
        format!("{:.d$}k", v / 1e3)
    } else {
        let d = decimals(step);
        format!("{v:.d$}")
    }
}

/// The finite points' ranges, padded so that no point sits on the frame;
/// `None` without finite points.
fn bounds(pts: impl Iterator<Item = (f64, f64)>) -> Option<((f64, f64), (f64, f64))> {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    let mut any = false;
    for (x, y) in pts.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        any = true;
    }
    if !any {
        return None;
    }
    let widen = |a: f64, b: f64| if b > a { (a, b) } else { (a - 0.5, b + 0.5) };
    let ((x0, x1), (y0, y1)) = (widen(x0, x1), widen(y0, y1));
    let pad = 0.05 * (y1 - y0);
    Some(((x0, x1), (y0 - pad, y1 + pad)))
}

/// The legend corner with the fewest points near it (each corner's box is
/// 40 % of the width and 35 % of the height), so that the legend hides as
/// little of the curves as it can.
fn emptiest_corner(
    pts: &[(f64, f64)],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> SeriesLabelPosition {
    let fx = |x: f64| (x - x0) / (x1 - x0);
    let fy = |y: f64| (y - y0) / (y1 - y0);
    let count = |right: bool, top: bool| {
        pts.iter()
            .filter(|(x, y)| {
                let (u, v) = (fx(*x), fy(*y));
                (if right { u >= 0.6 } else { u <= 0.4 })
                    && (if top { v >= 0.65 } else { v <= 0.35 })
            })
            .count()
    };
    [
        (SeriesLabelPosition::UpperRight, count(true, true)),
        (SeriesLabelPosition::UpperLeft, count(false, true)),
        (SeriesLabelPosition::LowerRight, count(true, false)),
        (SeriesLabelPosition::LowerLeft, count(false, false)),
    ]
    .into_iter()
    .min_by_key(|c| c.1)
    .map(|c| c.0)
    .unwrap_or(SeriesLabelPosition::UpperRight)
}

/// The index ranges of a polyline in pixels (no two consecutive points
/// equal) split at every turn sharper than 90 degrees; neighbouring runs
/// share their end point, so the line stays connected.
fn runs_without_sharp_turns(px: &[(i32, i32)]) -> Vec<std::ops::Range<usize>> {
    let mut runs = Vec::new();
    let mut start = 0;
    for i in 1..px.len().saturating_sub(1) {
        let d = |a: (i32, i32), b: (i32, i32)| (i64::from(b.0 - a.0), i64::from(b.1 - a.1));
        let (u, v) = (d(px[i - 1], px[i]), d(px[i], px[i + 1]));
        if u.0 * v.0 + u.1 * v.1 < 0 {
            runs.push(start..i + 1);
            start = i;
        }
    }
    runs.push(start..px.len());
    runs
}

/// A chart of f64 axes.
type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A chart on `area` with `title` above it, room for the tick labels
/// (`y_room` pixels left of the axis) and the data ranges `x` and `y`.
fn chart_on<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    title: &str,
    y_room: u32,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
) -> Result<Chart<'a, DB>> {
    for (axis, r) in [("x", &x), ("y", &y)] {
        // plotters asserts on a non-finite axis; an empty one draws nothing.
        anyhow::ensure!(
            r.start.is_finite() && r.end.is_finite() && r.start < r.end,
            "{title}: the {axis} axis needs finite bounds with start < end, got {}..{}",
            r.start,
            r.end
        );
    }
    ChartBuilder::on(area)
        .caption(title, (FAMILY, 16))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(y_room)
        .build_cartesian_2d(x, y)
        .map_err(de)
}

/// The legend of the series drawn with labels, at `pos`.
fn draw_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    pos: SeriesLabelPosition,
) -> Result<()> {
    chart
        .configure_series_labels()
        .position(pos)
        .label_font((FAMILY, 12))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .draw()
        .map_err(de)
}

/// The axes: `labels` ticks a side labelled by [`fmt_tick`] for tick
/// spacings `steps`, the axis labels and, with `grid`, light grid lines.
fn draw_mesh<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    (x_label, y_label): (&str, &str),
    labels: usize,
    (x_step, y_step): (f64, f64),
    grid: bool,
) -> Result<()> {
    let (x_fmt, y_fmt) = (
        |v: &f64| fmt_tick(*v, x_step),
        |v: &f64| fmt_tick(*v, y_step),
    );
    let mut mesh = chart.configure_mesh();
    mesh.x_labels(labels)
        .y_labels(labels)
        .x_desc(x_label)
        .y_desc(y_label)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .label_style((FAMILY, 12))
        .axis_desc_style((FAMILY, 13))
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(222, 222, 222));
    if !grid {
        mesh.disable_mesh();
    }
    mesh.draw().map_err(de)
}

/// Draws every layer's points, moved by `place` (for clamping), with a
/// legend entry for each named layer; whether any layer was named.
fn draw_layers<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    layers: &[Layer],
    place: impl Fn((f64, f64)) -> (f64, f64),
) -> Result<bool> {
    let mut named = false;
    for l in layers {
        let (color, radius) = (rgb(l.color), l.radius);
        let series = chart
            .draw_series(
                l.points
                    .iter()
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
                    .map(|&q| Circle::new(place(q), radius, color.filled())),
            )
            .map_err(de)?;
        if let Some(name) = &l.name {
            named = true;
            series
                .label(name.clone())
                .legend(move |(x, y)| Circle::new((x + 8, y), radius.max(3), color.filled()));
        }
    }
    Ok(named)
}

/// One curve: its legend name and its (x, y) points (non-finite ones are
/// left out).
pub struct Series {
    /// The legend entry.
    pub name: String,
    /// The points, in drawing order.
    pub points: Vec<(f64, f64)>,
}

/// One panel of curves.
pub struct LinePanel {
    /// The title above the panel.
    pub title: String,
    /// The y axis label, with its unit.
    pub y_label: String,
    /// The curves; a legend is drawn when there are several.
    pub series: Vec<Series>,
}

/// Panels of curves in a grid sharing one x axis label.
pub struct LineFigure {
    /// The panels, row by row.
    pub panels: Vec<LinePanel>,
    /// Panels per row.
    pub cols: usize,
    /// The x axis label, with its unit.
    pub x_label: String,
}

impl Figure for LineFigure {
    fn size(&self) -> (u32, u32) {
        let cols = self.cols.clamp(1, self.panels.len().max(1));
        let rows = self.panels.len().div_ceil(cols).max(1);
        (cols as u32 * 480, rows as u32 * 330)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        let cols = self.cols.clamp(1, self.panels.len().max(1));
        let rows = self.panels.len().div_ceil(cols).max(1);
        for (p, area) in self.panels.iter().zip(root.split_evenly((rows, cols))) {
            line_panel(p, &area, &self.x_label)?;
        }
        Ok(())
    }
}

/// A panel without data: its title and a note.
fn empty_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, title: &str) -> Result<()> {
    let (w, h) = area.dim_in_pixel();
    let style = TextStyle::from((FAMILY, 16).into_font()).color(&BLACK);
    area.draw(&Text::new(title.to_string(), (12, 8), style))
        .map_err(de)?;
    let note = TextStyle::from((FAMILY, 14).into_font()).color(&RGBColor(120, 120, 120));
    area.draw(&Text::new(
        "no data",
        (w as i32 / 2 - 25, h as i32 / 2),
        note,
    ))
    .map_err(de)
}

fn line_panel<DB: DrawingBackend>(
    p: &LinePanel,
    area: &DrawingArea<DB, Shift>,
    x_label: &str,
) -> Result<()> {
    let all: Vec<(f64, f64)> = p
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let Some(((x0, x1), (y0, y1))) = bounds(all.iter().copied()) else {
        return empty_panel(area, &p.title);
    };
    let mut chart = chart_on(area, &p.title, 62, x0..x1, y0..y1)?;
    let steps = ((x1 - x0) / 5.0, (y1 - y0) / 5.0);
    draw_mesh(&mut chart, (x_label, &p.y_label), 6, steps, true)?;
    for (i, s) in p.series.iter().enumerate() {
        let color = rgb(palette(i));
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        let marks = pts.len() <= 60;
        // One point per pixel is all a line can show, and the bitmap
        // backend needs it so: it draws a wide line as one polygon, and a
        // zero-length segment or a turn sharper than 90 degrees gives that
        // polygon a spike. So the line is drawn in runs split at such turns.
        let mut pixels: Vec<((f64, f64), (i32, i32))> = Vec::with_capacity(pts.len());
        for q in pts {
            let px = chart.backend_coord(&q);
            if pixels.last().is_none_or(|&(_, last)| last != px) {
                pixels.push((q, px));
            }
        }
        let pts: Vec<(f64, f64)> = pixels.iter().map(|p| p.0).collect();
        let px: Vec<(i32, i32)> = pixels.iter().map(|p| p.1).collect();
        let runs = runs_without_sharp_turns(&px);
        chart
            .draw_series(
                runs.into_iter()
                    .map(|r| PathElement::new(pts[r].to_vec(), color.stroke_width(2))),
            )
            .map_err(de)?
            .label(s.name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
        if marks {
            chart
                .draw_series(pts.into_iter().map(|q| Circle::new(q, 3, color.filled())))
                .map_err(de)?;
        }
    }
    if p.series.len() > 1 {
        draw_legend(&mut chart, emptiest_corner(&all, (x0, x1), (y0, y1)))?;
    }
    Ok(())
}

/// Points of one colour and size, with an optional legend entry.
pub struct Layer {
    /// The legend entry (none: not in the legend).
    pub name: Option<String>,
    /// The points.
    pub points: Vec<(f64, f64)>,
    /// Their colour.
    pub color: [u8; 3],
    /// Their radius in pixels.
    pub radius: u32,
}

/// One square scatter panel.
pub struct ScatterPanel {
    /// The title above the panel.
    pub title: String,
    /// Layers, drawn in order (later ones on top).
    pub layers: Vec<Layer>,
}

/// Square panels side by side over the same range `[-range, range]²`.
/// Points outside it are drawn on its border.
pub struct ScatterFigure {
    /// The panels, left to right.
    pub panels: Vec<ScatterPanel>,
    /// Half the side of the square, in data units.
    pub range: f64,
    /// The x axis label, with its unit.
    pub x_label: String,
    /// The y axis label, with its unit.
    pub y_label: String,
}

impl Figure for ScatterFigure {
    fn size(&self) -> (u32, u32) {
        (self.panels.len().max(1) as u32 * 420, 440)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        let r = self.range;
        for (p, area) in self
            .panels
            .iter()
            .zip(root.split_evenly((1, self.panels.len().max(1))))
        {
            let mut chart = chart_on(&area, &p.title, 52, -r..r, -r..r)?;
            let labels = (self.x_label.as_str(), self.y_label.as_str());
            draw_mesh(&mut chart, labels, 5, (r / 2.0, r / 2.0), true)?;
            let clamp = |(x, y): (f64, f64)| (x.clamp(-r, r), y.clamp(-r, r));
            if draw_layers(&mut chart, &p.layers, clamp)? {
                draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
            }
        }
        Ok(())
    }
}

/// A filled or outlined shape of an arena map, in arena units (y up).
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    /// An axis-aligned rectangle from its lower-left to its upper-right corner.
    Rect {
        /// Lower-left corner.
        min: (f64, f64),
        /// Upper-right corner.
        max: (f64, f64),
        /// Fill colour.
        color: [u8; 3],
    },
    /// A disc, or with `ring` its outline.
    Disc {
        /// Centre.
        centre: (f64, f64),
        /// Radius in arena units.
        radius: f64,
        /// Colour.
        color: [u8; 3],
        /// Only the outline.
        ring: bool,
    },
    /// A straight segment one pixel wide.
    Segment {
        /// Start.
        from: (f64, f64),
        /// End.
        to: (f64, f64),
        /// Colour.
        color: [u8; 3],
    },
}

/// A circle of `radius` around `c` as a closed polygon of 48 vertices, in
/// data units (plotters' circles have pixel radii).
fn circle_points(c: (f64, f64), radius: f64) -> Vec<(f64, f64)> {
    (0..=48)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / 48.0;
            (c.0 + radius * a.cos(), c.1 + radius * a.sin())
        })
        .collect()
}

/// One arena map: a state's shapes and trajectories drawn over it.
pub struct ArenaPanel {
    /// The title above the map.
    pub title: String,
    /// The arena's side (the axes run from 0 to it).
    pub side: f64,
    /// The state, drawn in order.
    pub shapes: Vec<Shape>,
    /// Trajectories (or any points) drawn over the state.
    pub tracks: Vec<Layer>,
}

/// Arena maps side by side.
pub struct ArenaFigure {
    /// The maps, left to right.
    pub panels: Vec<ArenaPanel>,
}

impl Figure for ArenaFigure {
    fn size(&self) -> (u32, u32) {
        // A square plot area: 76 pixels of labels and margins across, 86 down.
        (self.panels.len().max(1) as u32 * 620, 630)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        for (p, area) in self
            .panels
            .iter()
            .zip(root.split_evenly((1, self.panels.len().max(1))))
        {
            arena_panel(p, &area)?;
        }
        Ok(())
    }
}

fn arena_panel<DB: DrawingBackend>(p: &ArenaPanel, area: &DrawingArea<DB, Shift>) -> Result<()> {
    let mut chart = chart_on(area, &p.title, 52, 0.0..p.side, 0.0..p.side)?;
    let labels = ("x (arena units)", "y (arena units)");
    draw_mesh(&mut chart, labels, 5, (p.side / 4.0, p.side / 4.0), false)?;
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(0.0, 0.0), (p.side, p.side)],
            RGBColor(250, 250, 250).filled(),
        )))
        .map_err(de)?;
    for s in &p.shapes {
        match *s {
            Shape::Rect { min, max, color } => chart
                .draw_series(std::iter::once(Rectangle::new(
                    [min, max],
                    rgb(color).filled(),
                )))
                .map(|_| ()),
            Shape::Disc {
                centre,
                radius,
                color,
                ring: false,
            } => chart
                .draw_series(std::iter::once(Polygon::new(
                    circle_points(centre, radius),
                    rgb(color).filled(),
                )))
                .map(|_| ()),
            Shape::Disc {
                centre,
                radius,
                color,
                ring: true,
            } => chart
                .draw_series(std::iter::once(PathElement::new(
                    circle_points(centre, radius),
                    rgb(color),
                )))
                .map(|_| ()),
            // A segment shorter than a pixel is left out (see `line_panel`).
            Shape::Segment { from, to, .. }
                if chart.backend_coord(&from) == chart.backend_coord(&to) =>
            {
                Ok(())
            }
            Shape::Segment { from, to, color } => chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![from, to],
                    rgb(color).stroke_width(2),
                )))
                .map(|_| ()),
        }
        .map_err(de)?;
    }
    // The legend goes where the map is emptiest: away from tracks and shapes.
    let occupied: Vec<(f64, f64)> = p
        .tracks
        .iter()
        .flat_map(|l| l.points.iter().copied())
        .chain(p.shapes.iter().map(|s| match *s {
            Shape::Rect { min, max, .. } => ((min.0 + max.0) / 2.0, (min.1 + max.1) / 2.0),
            Shape::Disc { centre, .. } => centre,
            Shape::Segment { from, .. } => from,
        }))
        .collect();
    if draw_layers(&mut chart, &p.tracks, |q| q)? {
        draw_legend(
            &mut chart,
            emptiest_corner(&occupied, (0.0, p.side), (0.0, p.side)),
        )?;
    }
    Ok(())
}

/// How a channel's values map to colours.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColourMap {
    /// Values in [0, 1], dark blue to yellow (plasma-like).
    Sequential,
    /// Values in [-1, 1], blue, white, red.
    Diverging,
}

impl ColourMap {
    /// The colour of `v` (clamped to the map's range).
    pub fn colour(self, v: f32) -> [u8; 3] {
        match self {
            Self::Sequential => {
                let stops = [
                    [13.0, 8.0, 135.0],
                    [126.0, 3.0, 168.0],
                    [204.0, 71.0, 120.0],
                    [248.0, 149.0, 64.0],
                    [240.0, 249.0, 33.0],
                ];
                let x = v.clamp(0.0, 1.0) * 4.0;
                let i = (x.floor() as usize).min(3);
                let f = x - i as f32;
                std::array::from_fn(|k| (stops[i][k] * (1.0 - f) + stops[i + 1][k] * f) as u8)
            }
            Self::Diverging => {
                let v = v.clamp(-1.0, 1.0);
                let f = 1.0 - v.abs();
                let g = (255.0 * f) as u8;
                if v < 0.0 {
                    [g, g, 255]
                } else {
                    [255, g, g]
                }
            }
        }
    }

    /// The range the map spans, for the title.
    fn range(self) -> &'static str {
        match self {
            Self::Sequential => "[0, 1]",
            Self::Diverging => "[-1, 1]",
        }
    }
}

/// One square grid of values, row 0 at the top.
pub struct Channel {
    /// The title above it (the map's range is appended).
    pub title: String,
    /// `side × side` values, row-major, row 0 at the top.
    pub values: Vec<f32>,
    /// The colour map.
    pub map: ColourMap,
}

/// Rows of channels drawn as heat maps, with cell indices on the axes.
pub struct GridFigure {
    /// The rows, top to bottom; a row may be shorter than the widest.
    pub rows: Vec<Vec<Channel>>,
    /// Cells per side of every channel.
    pub side: usize,
}

impl GridFigure {
    fn cols(&self) -> usize {
        self.rows.iter().map(Vec::len).max().unwrap_or(1).max(1)
    }
}

impl Figure for GridFigure {
    fn size(&self) -> (u32, u32) {
        (
            self.cols() as u32 * 300,
            self.rows.len().max(1) as u32 * 320,
        )
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        let areas = root.split_evenly((self.rows.len().max(1), self.cols()));
        let n = self.side as i32;
        for (r, row) in self.rows.iter().enumerate() {
            for (c, ch) in row.iter().enumerate() {
                ensure!(
                    ch.values.len() == self.side * self.side,
                    "channel `{}` has {} values, not {}",
                    ch.title,
                    ch.values.len(),
                    self.side * self.side
                );
                let area = &areas[r * self.cols() + c];
                let mut chart = ChartBuilder::on(area)
                    .caption(format!("{} {}", ch.title, ch.map.range()), (FAMILY, 14))
                    .margin(8)
                    .x_label_area_size(24)
                    .y_label_area_size(30)
                    .build_cartesian_2d(0..n, n..0)
                    .map_err(de)?;
                chart
                    .configure_mesh()
                    .disable_mesh()
                    .x_labels(5)
                    .y_labels(5)
                    .label_style((FAMILY, 11))
                    .draw()
                    .map_err(de)?;
                let cells = ch.values.iter().enumerate().map(|(k, &v)| {
                    let (y, x) = ((k / self.side) as i32, (k % self.side) as i32);
                    Rectangle::new([(x, y), (x + 1, y + 1)], rgb(ch.map.colour(v)).filled())
                });
                chart.draw_series(cells).map_err(de)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curves() -> LineFigure {
        LineFigure {
            panels: vec![
                LinePanel {
                    title: "held-out loss".into(),
                    y_label: "loss (MSE)".into(),
                    series: vec![
                        Series {
                            name: "bc-rnn-s0".into(),
                            points: vec![(1.0, 0.9), (2.0, f64::NAN), (3.0, 0.5)],
                        },
                        Series {
                            name: "codimad-s0".into(),
                            points: vec![(1.0, 0.8), (2.0, 0.6), (3.0, 0.55)],
                        },
                    ],
                },
                LinePanel {
                    title: "nothing yet".into(),
                    y_label: "%".into(),
                    series: vec![],
                },
            ],
            cols: 2,
            x_label: "epoch".into(),
        }
    }

    #[test]
    fn the_format_comes_from_the_extension_and_others_are_refused() {
        assert_eq!(Format::of(Path::new("a/b.PNG")).unwrap(), Format::Png);
        assert_eq!(Format::of(Path::new("b.svg")).unwrap(), Format::Svg);
        let e = Format::of(Path::new("fig.jpg")).unwrap_err().to_string();
        assert!(e.contains(".png or .svg"), "{e}");
        assert!(Format::of(Path::new("fig")).is_err());
    }

    #[test]
    fn a_png_has_the_figure_size_and_the_curves_colours() {
        let fig = curves();
        let bytes = render(&fig, Format::Png).unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), fig.size());
        let px: Vec<[u8; 3]> = buf[..info.buffer_size()]
            .chunks(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        for c in [palette(0), palette(1)] {
            assert!(px.contains(&c), "no pixel of colour {c:?}");
        }
        // Text was rasterised: dark pixels exist that are not a curve's.
        assert!(px.iter().any(|p| p[0] < 60 && p[1] < 60 && p[2] < 60));
    }

    #[test]
    fn an_svg_keeps_titles_axis_labels_and_legend_as_text() {
        let svg = String::from_utf8(render(&curves(), Format::Svg).unwrap()).unwrap();
        for s in [
            "held-out loss",
            "loss (MSE)",
            "epoch",
            "bc-rnn-s0",
            "codimad-s0",
            "no data",
        ] {
            assert!(svg.contains(s), "the SVG lacks `{s}`");
        }
        assert!(!svg.contains("NaN"), "a non-finite point reached the SVG");
    }

    #[test]
    fn a_bad_range_is_an_error_and_bad_points_are_dropped() {
        let scatter = |range: f64, points: Vec<(f64, f64)>| ScatterFigure {
            panels: vec![ScatterPanel {
                title: "actions".into(),
                layers: vec![Layer {
                    name: Some("samples".into()),
                    points,
                    color: palette(0),
                    radius: 3,
                }],
            }],
            range,
            x_label: "vx".into(),
            y_label: "vy".into(),
        };
        for r in [-50.0, 0.0, f64::NAN, f64::INFINITY] {
            let e = render(&scatter(r, vec![(1.0, 2.0)]), Format::Svg).unwrap_err();
            assert!(e.to_string().contains("finite bounds"), "range {r}: {e}");
        }
        let ok = scatter(
            50.0,
            vec![(1.0, 2.0), (f64::NAN, 0.0), (0.0, f64::INFINITY)],
        );
        let svg = String::from_utf8(render(&ok, Format::Svg).unwrap()).unwrap();
        assert_eq!(
            svg.matches("<circle").count(),
            1 + 1,
            "one point and its legend mark"
        );
    }

    #[test]
    fn ticks_use_k_and_m_and_enough_decimals() {
        assert_eq!(fmt_tick(1_200_000.0, 200_000.0), "1.2M");
        assert_eq!(fmt_tick(2_000_000.0, 1_000_000.0), "2M");
        assert_eq!(fmt_tick(40_000.0, 20_000.0), "40k");
        assert_eq!(fmt_tick(0.55, 0.05), "0.55");
        assert_eq!(fmt_tick(12.0, 2.0), "12");
        // Close ticks on a narrow throughput or step axis stay apart.
        let narrow: Vec<String> = [57_000.0, 57_500.0, 58_000.0, 58_500.0]
            .iter()
            .map(|&v| fmt_tick(v, 400.0))
            .collect();
        assert_eq!(narrow, ["57.0k", "57.5k", "58.0k", "58.5k"]);
        assert_eq!(fmt_tick(1_210_000.0, 2_000.0), "1.210M");
    }

    #[test]
    fn a_line_is_split_at_turns_sharper_than_a_right_angle() {
        let straight = [(0, 0), (1, 0), (2, 1), (3, 1)];
        assert_eq!(runs_without_sharp_turns(&straight), vec![0..4]);
        // Up, then nearly straight back down: the spike case.
        let spike = [(0, 10), (1, 0), (2, 10), (3, 10)];
        assert_eq!(runs_without_sharp_turns(&spike), vec![0..2, 1..4]);
        assert_eq!(runs_without_sharp_turns(&[(0, 0)]), vec![0..1]);
    }

    #[test]
    fn the_legend_goes_to_the_emptiest_corner() {
        // A rising curve fills the lower left and upper right.
        let rising: Vec<(f64, f64)> = (0..=10).map(|i| (i as f64, i as f64)).collect();
        let pos = emptiest_corner(&rising, (0.0, 10.0), (0.0, 10.0));
        assert!(
            matches!(
                pos,
                SeriesLabelPosition::UpperLeft | SeriesLabelPosition::LowerRight
            ),
            "{pos:?}"
        );
        let falling: Vec<(f64, f64)> = (0..=10).map(|i| (i as f64, 10.0 - i as f64)).collect();
        let pos = emptiest_corner(&falling, (0.0, 10.0), (0.0, 10.0));
        assert!(
            matches!(
                pos,
                SeriesLabelPosition::UpperRight | SeriesLabelPosition::LowerLeft
            ),
            "{pos:?}"
        );
    }

    #[test]
    fn a_grid_refuses_a_channel_of_the_wrong_size() {
        let fig = GridFigure {
            rows: vec![vec![Channel {
                title: "short".into(),
                values: vec![0.0; 10],
                map: ColourMap::Sequential,
            }]],
            side: 4,
        };
        let e = render(&fig, Format::Png).unwrap_err().to_string();
        assert!(e.contains("`short` has 10 values, not 16"), "{e}");
    }

    #[test]
    fn colour_maps_span_their_ranges() {
        assert_eq!(ColourMap::Sequential.colour(0.0), [13, 8, 135]);
        assert_eq!(ColourMap::Sequential.colour(2.0), [240, 249, 33]);
        assert_eq!(ColourMap::Diverging.colour(0.0), [255, 255, 255]);
        assert_eq!(ColourMap::Diverging.colour(-1.0), [0, 0, 255]);
        assert_eq!(ColourMap::Diverging.colour(1.0), [255, 0, 0]);
    }

    #[test]
    fn an_arena_map_draws_its_shapes_and_tracks() {
        let fig = ArenaFigure {
            panels: vec![ArenaPanel {
                title: "pursuit".into(),
                side: 200.0,
                shapes: vec![
                    Shape::Rect {
                        min: (10.0, 10.0),
                        max: (60.0, 40.0),
                        color: [90, 90, 90],
                    },
                    Shape::Disc {
                        centre: (150.0, 150.0),
                        radius: 10.0,
                        color: [220, 30, 30],
                        ring: false,
                    },
                ],
                tracks: vec![Layer {
                    name: Some("seed 0".into()),
                    points: vec![(100.0, 100.0), (101.0, 102.0)],
                    color: palette(2),
                    radius: 2,
                }],
            }],
        };
        let svg = String::from_utf8(render(&fig, Format::Svg).unwrap()).unwrap();
        assert!(svg.contains("x (arena units)") && svg.contains("seed 0"));
        let png = render(&fig, Format::Png).unwrap();
        let mut r = png::Decoder::new(std::io::Cursor::new(png))
            .read_info()
            .unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        r.next_frame(&mut buf).unwrap();
        let has = |c: [u8; 3]| buf.chunks(3).any(|p| p == c);
        assert!(has([90, 90, 90]) && has([220, 30, 30]) && has(palette(2)));
    }
}

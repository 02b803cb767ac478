//! Pictures of an episode trace, in the paper's colours: the VIP brown, its goal green, the
//! bodyguards blue, the bystanders red, the stores gray. SVG and PNG show the final state with
//! everyone's trail; a GIF animates the episode, one frame per step.

use crate::trace::{TraceHeader, TraceStep};
use crate::world::Kind;
use anyhow::{bail, Context as _};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

const VIP: RGBColor = RGBColor(128, 64, 64);
const GOAL: RGBColor = RGBColor(38, 166, 38);
const BODYGUARD: RGBColor = RGBColor(64, 90, 217);
const BYSTANDER: RGBColor = RGBColor(204, 0, 0);
const STORE: RGBColor = RGBColor(191, 191, 191);

/// What to draw besides the agents.
#[derive(Debug, Clone, Copy)]
pub struct RenderOptions {
    /// The ring `m ≤ |x − VIP| ≤ d` the bodyguards should hold.
    pub ring: bool,
    /// Sight lines from threatening bystanders to the VIP: red if open, gray if blocked.
    pub sight_lines: bool,
    /// Picture side in pixels.
    pub pixels: u32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { ring: true, sight_lines: true, pixels: 640 }
    }
}

/// Writes `out` (`.svg`, `.png` or `.gif`, by its extension).
pub fn render(
    header: &TraceHeader,
    steps: &[TraceStep],
    out: &Path,
    options: &RenderOptions,
) -> anyhow::Result<()> {
    register_font();
    let px = options.pixels;
    let last = steps.len() - 1;
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "svg" => {
            let root = SVGBackend::new(out, (px, px)).into_drawing_area();
            draw_frame(&root, header, steps, last, options)?;
            root.present().map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?;
        }
        "png" => {
            let buffer = rgb_frame(header, steps, last, options)?;
            image::save_buffer(out, &buffer, px, px, image::ColorType::Rgb8)
                .with_context(|| format!("cannot write {}", out.display()))?;
        }
        "gif" => {
            let file =
                std::fs::File::create(out).with_context(|| format!("cannot create {}", out.display()))?;
            let side = u16::try_from(px).context("GIF side must fit in 16 bits")?;
            let mut encoder = gif::Encoder::new(std::io::BufWriter::new(file), side, side, &[])?;
            encoder.set_repeat(gif::Repeat::Infinite)?;
            for i in 0..steps.len() {
                let buffer = rgb_frame(header, steps, i, options)?;
                let mut frame = gif::Frame::from_rgb_speed(side, side, &buffer, 10);
                frame.delay = if i == last { 150 } else { 15 };
                encoder.write_frame(&frame).with_context(|| format!("cannot write {}", out.display()))?;
            }
        }
        other => bail!("cannot render to {:?}: expected a .svg, .png or .gif file name", other),
    }
    Ok(())
}

/// Makes the bundled font the "sans-serif" of every picture (idempotent).
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // Bundled so that pictures need no system fonts (DejaVu Sans, see assets/).
        let font: &'static [u8] = include_bytes!("../assets/DejaVuSans.ttf");
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, font);
    });
}

fn rgb_frame(
    header: &TraceHeader,
    steps: &[TraceStep],
    upto: usize,
    options: &RenderOptions,
) -> anyhow::Result<Vec<u8>> {
    let px = options.pixels;
    let mut buffer = vec![0u8; (px * px * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (px, px)).into_drawing_area();
        draw_frame(&root, header, steps, upto, options)?;
        root.present().map_err(|e| anyhow::anyhow!("drawing failed: {e}"))?;
    }
    Ok(buffer)
}

/// The square region of the world shown: the mall, grown to include everyone who left it.
fn view(steps: &[TraceStep], half: f32) -> (f32, f32) {
    let reach = steps
        .iter()
        .flat_map(|s| &s.entities)
        .map(|e| e.pos[0].abs().max(e.pos[1].abs()) + e.size)
        .fold(half * 1.1, f32::max);
    (-reach, reach)
}

fn draw_frame<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    header: &TraceHeader,
    steps: &[TraceStep],
    upto: usize,
    options: &RenderOptions,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let fail = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("drawing failed: {e:?}");
    root.fill(&WHITE).map_err(fail)?;
    let scenario = &header.config.scenario;
    let step = &steps[upto];
    let caption = format!(
        "{} · t = {}/{} · residual threat {:.3} · total {:.3}",
        header.policy, step.t, scenario.episode_steps, step.residual_threat, step.total_threat
    );
    let (lo, hi) = view(steps, scenario.mall_half_size);
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 16))
        .margin(10)
        .build_cartesian_2d(lo..hi, lo..hi)
        .map_err(fail)?;
    let (w, _) = chart.plotting_area().dim_in_pixel();
    let to_px = |size: f32| ((size / (hi - lo)) * w as f32).max(1.0) as i32;

    let h = scenario.mall_half_size;
    chart
        .draw_series(std::iter::once(Rectangle::new([(-h, -h), (h, h)], STORE.stroke_width(2))))
        .map_err(fail)?;
    let stores = header.stores.iter().map(|s| {
        let colour = if *s == step.vip_goal { GOAL } else { STORE };
        Circle::new((s[0], s[1]), to_px(scenario.store_size), colour.filled())
    });
    chart.draw_series(stores).map_err(fail)?;

    let vip = step.entities.iter().find(|e| e.kind == Kind::Vip).context("trace step without a VIP")?;
    if options.ring {
        for radius in [scenario.reward.ring_min, scenario.reward.ring_max] {
            let ring =
                Circle::new((vip.pos[0], vip.pos[1]), to_px(radius), BODYGUARD.mix(0.35).stroke_width(1));
            chart.draw_series(std::iter::once(ring)).map_err(fail)?;
        }
    }
    if options.sight_lines {
        let bystanders = step.entities.iter().filter(|e| e.kind == Kind::Bystander);
        for (b, &blocked) in bystanders.zip(&step.blocked) {
            let d = ((b.pos[0] - vip.pos[0]).powi(2) + (b.pos[1] - vip.pos[1]).powi(2)).sqrt();
            if d > scenario.threat.safe_distance {
                continue;
            }
            let style =
                if blocked { BLACK.mix(0.25).stroke_width(1) } else { BYSTANDER.mix(0.8).stroke_width(2) };
            let line = PathElement::new(vec![(b.pos[0], b.pos[1]), (vip.pos[0], vip.pos[1])], style);
            chart.draw_series(std::iter::once(line)).map_err(fail)?;
        }
    }
    for (i, entity) in step.entities.iter().enumerate() {
        let trail: Vec<(f32, f32)> =
            steps[..=upto].iter().map(|s| (s.entities[i].pos[0], s.entities[i].pos[1])).collect();
        chart
            .draw_series(std::iter::once(PathElement::new(trail, colour(entity.kind).mix(0.3))))
            .map_err(fail)?;
    }
    let discs = step
        .entities
        .iter()
        .map(|e| Circle::new((e.pos[0], e.pos[1]), to_px(e.size), colour(e.kind).filled()));
    chart.draw_series(discs).map_err(fail)?;
    Ok(())
}

fn colour(kind: Kind) -> RGBColor {
    match kind {
        Kind::Vip => VIP,
        Kind::Bystander => BYSTANDER,
        Kind::Bodyguard => BODYGUARD,
        Kind::Store => STORE,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::PolicySpec;
    use proto::config::Config;

    #[test]
    fn renders_every_format_and_refuses_others() {
        let config = Config::parse("").unwrap();
        let (header, steps) = crate::trace::record(&config, &PolicySpec::ThreatVector, 2).unwrap();
        let dir = std::env::temp_dir().join(format!("bodyguard-render-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let options = RenderOptions { pixels: 200, ..Default::default() };
        for ext in ["svg", "png", "gif"] {
            let out = dir.join(format!("episode.{ext}"));
            render(&header, &steps, &out, &options).unwrap();
            assert!(std::fs::metadata(&out).unwrap().len() > 500, "{ext} is not empty");
        }
        let png = image::open(dir.join("episode.png")).unwrap().to_rgb8();
        assert!(
            png.pixels().any(|p| p.0 == [BODYGUARD.0, BODYGUARD.1, BODYGUARD.2]),
            "bodyguards drawn in blue"
        );
        assert!(render(&header, &steps, &dir.join("episode.bmp"), &options).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}

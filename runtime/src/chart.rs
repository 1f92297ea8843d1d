//! A horizontal bar chart as PNG, with an 8x8 bitmap font: no font files, no plotting
//! library, so the bench can draw its figure on the controller itself.

use font8x8::legacy::BASIC_LEGACY;
use image::{Rgb, RgbImage};

const BG: Rgb<u8> = Rgb([255, 255, 255]);
const INK: Rgb<u8> = Rgb([30, 30, 30]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
/// One colour per bar, in order (MonoLift first).
const BARS: [Rgb<u8>; 4] = [
    Rgb([214, 83, 43]),
    Rgb([76, 114, 176]),
    Rgb([140, 140, 140]),
    Rgb([85, 168, 104]),
];

/// One bar: its label, its value and the text printed at its end.
pub struct Bar {
    pub label: String,
    pub value: f64,
    pub text: String,
}

fn text(img: &mut RgbImage, x: u32, y: u32, s: &str, scale: u32, colour: Rgb<u8>) {
    for (i, ch) in s.chars().enumerate() {
        let glyph = BASIC_LEGACY[(ch as usize).min(127)];
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8u32 {
                if bits >> col & 1 == 1 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let (px, py) = (x + (i as u32 * 8 + col) * scale + dx, y + row as u32 * scale + dy);
                            if px < img.width() && py < img.height() {
                                img.put_pixel(px, py, colour);
                            }
                        }
                    }
                }
            }
        }
    }
}

fn fill(img: &mut RgbImage, x0: u32, y0: u32, w: u32, h: u32, colour: Rgb<u8>) {
    for y in y0..(y0 + h).min(img.height()) {
        for x in x0..(x0 + w).min(img.width()) {
            img.put_pixel(x, y, colour);
        }
    }
}

/// Bars on a log10 axis (the values span orders of magnitude), labelled left, valued right.
pub fn bar_chart(title: &str, axis: &str, bars: &[Bar]) -> RgbImage {
    let label_w = bars.iter().map(|b| b.label.len()).max().unwrap_or(0) as u32 * 8 * 2 + 20;
    let (plot_w, bar_h, gap, top) = (560u32, 36u32, 18u32, 56u32);
    let text_w = bars.iter().map(|b| b.text.len()).max().unwrap_or(0) as u32 * 16 + 24;
    let width = label_w + plot_w + text_w.max(150);
    let height = top + bars.len() as u32 * (bar_h + gap) + 50;
    let mut img = RgbImage::from_pixel(width, height, BG);
    text(&mut img, 12, 14, title, 2, INK);
    let positive: Vec<f64> = bars
        .iter()
        .map(|b| b.value)
        .filter(|v| *v > 0.0 && v.is_finite())
        .collect();
    let lo = (positive.iter().cloned().fold(f64::INFINITY, f64::min).max(1e-3) * 0.5)
        .log10()
        .floor();
    let hi = positive
        .iter()
        .cloned()
        .fold(0.0, f64::max)
        .max(1e-3)
        .log10()
        .ceil()
        .max(lo + 1.0);
    let px = |v: f64| (((v.max(1e-9).log10() - lo) / (hi - lo)).clamp(0.0, 1.0) * plot_w as f64) as u32;
    // Decade grid lines with their values.
    let mut d = lo;
    let bottom = top + bars.len() as u32 * (bar_h + gap);
    while d <= hi + 1e-9 {
        let x = label_w + px(10f64.powf(d));
        fill(&mut img, x, top - 6, 1, bottom - top + 6, GRID);
        let v = 10f64.powf(d);
        let s = if v >= 1.0 { format!("{v:.0}") } else { format!("{v}") };
        text(&mut img, x.saturating_sub(s.len() as u32 * 4), bottom + 6, &s, 1, INK);
        d += 1.0;
    }
    text(
        &mut img,
        label_w + plot_w / 2 - axis.len() as u32 * 4,
        bottom + 24,
        axis,
        1,
        INK,
    );
    for (i, b) in bars.iter().enumerate() {
        let y = top + i as u32 * (bar_h + gap);
        text(&mut img, 10, y + bar_h / 2 - 8, &b.label, 2, INK);
        let w = px(b.value).max(2);
        fill(&mut img, label_w, y, w, bar_h, BARS[i % BARS.len()]);
        text(&mut img, label_w + w + 8, y + bar_h / 2 - 8, &b.text, 2, INK);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bars_are_log_scaled_and_ordered() {
        let bars = vec![
            Bar {
                label: "A".into(),
                value: 10.0,
                text: "10".into(),
            },
            Bar {
                label: "B".into(),
                value: 1000.0,
                text: "1000".into(),
            },
        ];
        let img = bar_chart("t", "ms", &bars);
        // Count each bar's coloured pixels along its middle row: B spans two decades more.
        let row_len = |i: u32, c: Rgb<u8>| {
            (0..img.width())
                .filter(|&x| *img.get_pixel(x, 56 + i * 54 + 30) == c)
                .count()
        };
        let (a, b) = (row_len(0, BARS[0]), row_len(1, BARS[1]));
        assert!(a > 0 && b > 0);
        // Axis from 10^0 to 10^3 (the smallest bar keeps a visible length): A ends at one
        // third of the 560-pixel plot, B fills it.
        assert!((185..=188).contains(&a) && b == 560, "a {a} b {b}");
    }
}

//! The main job's `curves.svg`: training loss and validation metrics against the step.

use serde_json::Value;

/// Loss (per step, smoothed) and validation minFDE_6 / brier-minFDE_6 per epoch.
pub fn curves_svg(train_log: &[Value], val_log: &[Value]) -> String {
    let (w, h, pad) = (900.0, 420.0, 50.0);
    let mut svg = format!(
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{}" font-family="sans-serif"><rect width="100%" height="100%" fill="#fff"/>"##,
        2.0 * h
    );
    let panel = |svg: &mut String, top: f64, title: &str, series: &[(&str, Vec<(f64, f64)>)]| {
        let xs: Vec<f64> = series
            .iter()
            .flat_map(|(_, s)| s.iter().map(|p| p.0))
            .collect();
        let ys: Vec<f64> = series
            .iter()
            .flat_map(|(_, s)| s.iter().map(|p| p.1))
            .filter(|v| v.is_finite())
            .collect();
        if xs.is_empty() || ys.is_empty() {
            return;
        }
        let (x0, x1) = (
            xs.iter().cloned().fold(f64::INFINITY, f64::min),
            xs.iter()
                .cloned()
                .fold(f64::NEG_INFINITY, f64::max)
                .max(1.0),
        );
        let (y0, y1) = (
            ys.iter().cloned().fold(f64::INFINITY, f64::min),
            ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        );
        let (y0, y1) = if (y1 - y0).abs() < 1e-9 {
            (y0 - 1.0, y1 + 1.0)
        } else {
            (y0, y1)
        };
        let px = |x: f64| pad + (x - x0) / (x1 - x0).max(1e-9) * (w - 2.0 * pad);
        let py = |y: f64| top + h - pad - (y - y0) / (y1 - y0) * (h - 2.0 * pad);
        svg.push_str(&format!(r##"<text x="{pad}" y="{}" font-size="15">{title}</text><rect x="{pad}" y="{}" width="{}" height="{}" fill="none" stroke="#999"/>"##, top + 25.0, top + pad, w - 2.0 * pad, h - 2.0 * pad));
        svg.push_str(&format!(r##"<text x="5" y="{:.0}" font-size="11">{y1:.2}</text><text x="5" y="{:.0}" font-size="11">{y0:.2}</text><text x="{:.0}" y="{:.0}" font-size="11">{x1:.0}</text>"##, py(y1) + 4.0, py(y0), px(x1) - 20.0, top + h - pad + 15.0));
        let colors = ["#2e86de", "#e74c3c", "#27ae60", "#8e44ad"];
        for (i, (name, points)) in series.iter().enumerate() {
            let d: String = points
                .iter()
                .enumerate()
                .map(|(j, p)| {
                    format!(
                        "{}{:.1},{:.1} ",
                        if j == 0 { "M" } else { "L" },
                        px(p.0),
                        py(p.1)
                    )
                })
                .collect();
            svg.push_str(&format!(r#"<path d="{d}" fill="none" stroke="{}" stroke-width="1.6"/><text x="{}" y="{}" font-size="12" fill="{}">{name}</text>"#, colors[i % 4], w - 260.0, top + 25.0 + 15.0 * i as f64, colors[i % 4]));
        }
    };
    let smooth = |key: &str| -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        let mut ema: Option<f64> = None;
        for v in train_log {
            if let (Some(s), Some(l)) = (v["step"].as_f64(), v[key].as_f64()) {
                ema = Some(ema.map_or(l, |e| 0.95 * e + 0.05 * l));
                out.push((s, ema.unwrap_or(l)));
            }
        }
        out
    };
    panel(
        &mut svg,
        0.0,
        "training loss (EMA 0.95) vs step",
        &[
            ("total", smooth("loss")),
            ("regression (NLL)", smooth("regression")),
            ("classification", smooth("classification")),
            ("endpoint", smooth("endpoint")),
        ],
    );
    let val = |key: &str| -> Vec<(f64, f64)> {
        val_log
            .iter()
            .filter_map(|v| Some((v["step"].as_f64()?, v[key].as_f64()?)))
            .collect()
    };
    panel(
        &mut svg,
        h,
        "validation vs step",
        &[
            ("minFDE_6", val("minFDE_6")),
            ("brier_minFDE_6", val("brier_minFDE_6")),
            ("minADE_6", val("minADE_6")),
            ("MR_6", val("MR_6")),
        ],
    );
    svg.push_str("</svg>");
    svg
}

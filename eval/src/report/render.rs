//! A report as Markdown and as SVG plots.

use super::{Group, Report};

/// One decimal, or "–" where JSON would hold null (a non-finite value).
fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.1}")
    } else {
        "–".into()
    }
}

/// A p-value: four decimals, or two significant digits in exponent form below 1e-4, where four
/// decimals would print an exact test's tiny p as 0.
fn p_value(p: f64) -> String {
    if p >= 1e-4 || p == 0.0 || !p.is_finite() {
        format!("{p:.4}")
    } else {
        format!("{p:.1e}")
    }
}

fn row(name: &str, g: &Group) -> String {
    format!(
        "| {name} | {} | {} | {} | [{}, {}] | {} |\n",
        g.n,
        g.successes,
        pct(g.sr),
        pct(g.wilson95[0]),
        pct(g.wilson95[1]),
        g.pride_at(0.5).map_or_else(|| "–".into(), |p| pct(p.value))
    )
}

/// A Markdown summary: overall, per axis and per task, the bootstrap interval, the paraphrase
/// drop and the comparison with a baseline when present.
pub fn markdown(r: &Report) -> String {
    let mut s = String::new();
    s.push_str(
        "| group | n | successes | SR | Wilson 95% | PRIDE(0.5) |\n|---|---|---|---|---|---|\n",
    );
    s.push_str(&row("all", &r.all));
    for (k, g) in &r.by_axis {
        s.push_str(&row(k, g));
    }
    for (k, g) in &r.by_task {
        s.push_str(&row(&format!("task {k}"), g));
    }
    if r.errors > 0 {
        s.push_str(&format!(
            "\n{} episodes could not be judged (error records): not counted above.\n",
            r.errors
        ));
    }
    if let Some(b) = r.task_bootstrap95 {
        s.push_str(&format!(
            "\nTask bootstrap 95% of SR (tasks resampled): [{}, {}]",
            pct(b[0]),
            pct(b[1])
        ));
        if let Some(w) = r.within_task_bootstrap95 {
            s.push_str(&format!(
                "; within-task bootstrap (episodes resampled in each task): [{}, {}]",
                pct(w[0]),
                pct(w[1])
            ));
        }
        s.push('\n');
    }
    if let Some(d) = &r.paraphrase_drop {
        s.push_str(&format!(
            "\nParaphrase drop vs the canonical episode of the same task and init state ({} episodes): canonical {}, paraphrased {}, drop {} points; outcomes agree in {}\n",
            d.n,
            pct(d.canonical_sr),
            pct(d.paraphrased_sr),
            pct(d.drop),
            d.agreeing
        ));
    }
    if let Some(m) = &r.mcnemar {
        s.push_str(&format!(
            "\nvs baseline: SR diff {} points over {} pairs; McNemar b = {}, c = {}, p = {}\n",
            pct(r.sr_diff.unwrap_or(f64::NAN)),
            m.pairs,
            m.b,
            m.c,
            p_value(m.p)
        ));
    }
    s
}

/// SVG plots: success rate per axis, and PRIDE against α.
pub fn svg_plots(r: &Report) -> (String, String) {
    let (w, h, pad) = (480.0, 300.0, 40.0);
    let mut bars = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<text x=\"{pad}\" y=\"20\">Success rate per axis (%)</text>\n");
    let bw = (w - 2.0 * pad) / r.by_axis.len().max(1) as f64;
    for (i, (k, g)) in r.by_axis.iter().enumerate() {
        let sr = if g.sr.is_finite() { g.sr } else { 0.0 };
        let bh = (h - 2.0 * pad) * sr / 100.0;
        let x = pad + i as f64 * bw + bw * 0.15;
        bars.push_str(&format!("<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"#4a78b5\"/>\n<text x=\"{x:.1}\" y=\"{:.1}\">{k} {sr:.1}</text>\n", h - pad - bh, bw * 0.7, h - pad + 15.0));
    }
    bars.push_str("</svg>\n");
    let mut line = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<text x=\"{pad}\" y=\"20\">PRIDE against α (%)</text>\n<polyline fill=\"none\" stroke=\"#b54a4a\" stroke-width=\"2\" points=\"");
    let finite = |p: &Option<f64>| p.filter(|v| v.is_finite());
    for (a, val) in r
        .alpha_sweep
        .iter()
        .filter_map(|(a, p)| finite(p).map(|p| (a, p)))
    {
        line.push_str(&format!(
            "{:.1},{:.1} ",
            pad + a * (w - 2.0 * pad),
            h - pad - (h - 2.0 * pad) * val / 100.0
        ));
    }
    line.push_str(&format!("\"/>\n<text x=\"{pad}\" y=\"{}\">α = 0</text><text x=\"{}\" y=\"{}\">α = 1</text>\n</svg>\n", h - pad + 15.0, w - pad - 30.0, h - pad + 15.0));
    (bars, line)
}

#[cfg(test)]
mod tests {
    #[test]
    fn p_values_below_four_decimals_keep_their_digits() {
        assert_eq!(super::p_value(0.0072), "0.0072");
        assert_eq!(super::p_value(1.0), "1.0000");
        // exact McNemar 25 : 1: 2 · (1 + 26) / 2^26
        assert_eq!(super::p_value(54.0 / 67_108_864.0), "8.0e-7");
    }
}

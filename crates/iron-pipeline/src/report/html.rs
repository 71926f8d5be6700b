//! The HTML of `iron report`: one page, images inlined as base64 data URLs and charts as inline
//! SVG, so the file opens anywhere without the files beside it and without network access.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use base64::Engine as _;
use iron_neural::logging::MetricsRecord;

use crate::calibration::CalibrationReport;
use crate::eval::AOV_COMPARISONS;

/// Escapes text for HTML element content and attribute values.
pub fn escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// A PNG file as an `<img>` with a data URL.
fn png_img(path: &Path, alt: &str) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(format!(
        "<img alt=\"{}\" src=\"data:image/png;base64,{}\">",
        escape(alt),
        base64::engine::general_purpose::STANDARD.encode(bytes)
    ))
}

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1500px}\
h1{font-size:22px}h2{font-size:18px;margin-top:32px;border-bottom:1px solid #ccc}\
table{border-collapse:collapse;font-size:13px}\
td,th{border:1px solid #ddd;padding:3px 8px;text-align:right}\
th{background:#f3f3f3}td.l,th.l{text-align:left}.views img{width:256px;image-rendering:pixelated}\
.views td{padding:2px;text-align:center}.charts svg{margin:4px}.turntable img{max-width:100%}\
pre{background:#f7f7f7;padding:10px;font-size:12px;overflow:auto;max-height:480px}\
.note{color:#8a5a00}.cap{font-size:12px;color:#555}";

/// The page being built, section by section.
pub struct Page {
    body: String,
    title: String,
    /// (anchor, heading) of each section, in order.
    sections: Vec<(String, String)>,
}

/// (JSON key of the summary and of each view, label, decimals) of the metrics tables.
const METRICS: [(&str, &str, usize); 11] = [
    ("psnr", "PSNR (dB)", 2),
    ("psnr_masked", "PSNR in mask (dB)", 2),
    ("ssim", "SSIM", 4),
    ("mask_iou", "silhouette IoU", 4),
    ("normal_error_deg", "normal error (°)", 2),
    ("diffuse_albedo_psnr", "diffuse albedo PSNR (dB)", 2),
    (
        "diffuse_albedo_psnr_scaled",
        "diffuse albedo PSNR, scaled (dB)",
        2,
    ),
    ("specular_albedo_mae", "specular albedo |error|", 4),
    (
        "specular_albedo_mae_scaled",
        "specular albedo |error|, scaled",
        4,
    ),
    ("roughness_median_abs_error", "roughness median |error|", 4),
    ("roughness_mean_abs_error", "roughness mean |error|", 4),
];

fn num(v: &serde_json::Value, digits: usize) -> String {
    v.as_f64()
        .map_or_else(|| "–".to_owned(), |x| format!("{x:.digits$}"))
}

impl Page {
    /// An empty page titled `title`.
    pub fn new(title: &str) -> Self {
        Self {
            body: String::new(),
            title: title.to_owned(),
            sections: Vec::new(),
        }
    }

    /// A section heading with an anchor (`#` + the lower-case words joined by `-`), listed in
    /// the page's contents line.
    fn h2(&mut self, t: &str) {
        let id: String = t
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| !w.is_empty())
            .map(str::to_lowercase)
            .collect::<Vec<_>>()
            .join("-");
        let _ = writeln!(self.body, "<h2 id=\"{id}\">{}</h2>", escape(t));
        self.sections.push((id, t.to_owned()));
    }

    /// A remark in the page (something that could not be shown, and why).
    pub fn note(&mut self, t: &str) {
        let _ = writeln!(self.body, "<p class=\"note\">{}</p>", escape(t));
    }

    /// What was evaluated, on which data.
    pub fn intro(&mut self, run: &Path, eval: &serde_json::Value) {
        let s = |k: &str| escape(eval[k].as_str().unwrap_or("?"));
        let _ = writeln!(
            self.body,
            "<p>Run <code>{}</code>; rendered: {}; evaluated on the <code>{}</code> split of \
             <code>{}</code>. Written by iron {}.</p>",
            escape(&run.display().to_string()),
            s("source"),
            s("split"),
            s("data"),
            env!("CARGO_PKG_VERSION")
        );
    }

    /// The learned capture calibration and its errors (`iron eval`'s `calibration`), when the
    /// run learned one.
    fn calibration(&mut self, c: &serde_json::Value) {
        if c.is_null() {
            return;
        }
        let Ok(r) = serde_json::from_value::<CalibrationReport>(c.clone()) else {
            return;
        };
        let mut t = String::from("<table><tr><th class=\"l\">calibration (learned)</th></tr>\n");
        for line in r.lines() {
            let _ = writeln!(t, "<tr><td class=\"l\">{}</td></tr>", escape(&line));
        }
        t.push_str("</table>\n");
        self.body.push_str(&t);
    }

    /// The summary table (with Chamfer) and the per-view table.
    pub fn metrics(&mut self, eval: &serde_json::Value) {
        self.h2("Metrics");
        let summary = &eval["summary"];
        let mut t = String::from("<table><tr><th class=\"l\">metric</th><th>value</th></tr>\n");
        let _ = writeln!(
            t,
            "<tr><td class=\"l\">Chamfer L1 to the true mesh (IRON protocol)</td><td>{}</td></tr>",
            eval["chamfer_l1"]
                .as_f64()
                .map_or_else(|| "–".into(), |v| format!("{v:.3e}"))
        );
        for (key, label, d) in METRICS {
            let _ = writeln!(
                t,
                "<tr><td class=\"l\">{}</td><td>{}</td></tr>",
                escape(label),
                num(&summary[key], d)
            );
        }
        let _ = writeln!(
            t,
            "<tr><td class=\"l\">global diffuse albedo scale</td><td>{}</td></tr></table>",
            num(&summary["diffuse_albedo_scale"], 4)
        );
        self.body.push_str(&t);
        self.body.push_str(
            "<p class=\"cap\">PSNR and SSIM of the gamma-encoded images; material and normal \
             errors over the pixels both masks cover; the scaled figures after one global scale \
             of the diffuse albedo (the light–albedo ambiguity).</p>\n",
        );
        self.calibration(&eval["calibration"]);
        if let Some(notes) = eval["notes"].as_array() {
            for n in notes {
                self.note(n.as_str().unwrap_or_default());
            }
        }
        let mut v = String::from(
            "<details><summary>per view</summary><table><tr><th class=\"l\">view</th>",
        );
        for (_, label, _) in METRICS {
            let _ = write!(v, "<th>{}</th>", escape(label));
        }
        v.push_str("</tr>\n");
        for view in eval["views"].as_array().into_iter().flatten() {
            let _ = write!(
                v,
                "<tr><td class=\"l\">{}</td>",
                escape(view["name"].as_str().unwrap_or("?"))
            );
            for (key, _, d) in METRICS {
                let _ = write!(v, "<td>{}</td>", num(&view[key], d));
            }
            v.push_str("</tr>\n");
        }
        v.push_str("</table></details>\n");
        self.body.push_str(&v);
    }

    /// Each test view: image, normals and materials, prediction | truth, from `iron eval`'s PNGs.
    pub fn views(&mut self, eval_dir: &Path, eval: &serde_json::Value) -> Result<()> {
        self.h2("Test views: prediction | truth");
        let mut t = String::from(
            "<table class=\"views\"><tr><th class=\"l\">view</th><th>image</th><th>normals</th>\
             <th>diffuse albedo (× global scale)</th><th>specular albedo</th><th>roughness α \
             (black 0, white 1)</th></tr>\n",
        );
        let mut missing = Vec::new();
        for view in eval["views"].as_array().into_iter().flatten() {
            let name = view["name"].as_str().unwrap_or("?");
            let stem = Path::new(name)
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or(name);
            let _ = write!(t, "<tr><td class=\"l\">{}</td>", escape(name));
            let files = std::iter::once(format!("{stem}_side_by_side.png")).chain(
                AOV_COMPARISONS
                    .iter()
                    .map(|k| format!("{stem}_{k}_side_by_side.png")),
            );
            for f in files {
                let p = eval_dir.join(&f);
                if p.is_file() {
                    let _ = write!(t, "<td>{}</td>", png_img(&p, &f)?);
                } else {
                    missing.push(f);
                    t.push_str("<td>–</td>");
                }
            }
            t.push_str("</tr>\n");
        }
        t.push_str("</table>\n");
        self.body.push_str(&t);
        if !missing.is_empty() {
            self.note(&format!(
                "{} image(s) not in {} (the dataset lacks that ground truth, or the evaluation \
                 predates them: re-run `iron eval`): {}",
                missing.len(),
                eval_dir.display(),
                missing.join(", ")
            ));
        }
        Ok(())
    }

    /// Iterations and training time of each stage (the last logged record of each).
    pub fn timing(&mut self, records: &[MetricsRecord]) {
        let mut t = String::from(
            "<table><tr><th class=\"l\">stage</th><th>iterations</th><th>training time \
             (s)</th></tr>\n",
        );
        let mut any = false;
        for (stage, what) in [(1, "1: NeuS volume rendering"), (2, "2: edge-aware PBR")] {
            if let Some(r) = records.iter().rev().find(|r| r.stage == stage) {
                any = true;
                let _ = writeln!(
                    t,
                    "<tr><td class=\"l\">{what}</td><td>{}</td><td>{:.1}</td></tr>",
                    r.iteration, r.seconds
                );
            }
        }
        t.push_str("</table>\n");
        if any {
            self.h2("Training");
            self.body.push_str(&t);
        }
    }

    /// The training curves (inline SVG charts).
    pub fn curves(&mut self, charts: &[String]) {
        self.h2("Training curves");
        if charts.is_empty() {
            self.note("no logged training steps");
            return;
        }
        self.body.push_str(
            "<p class=\"cap\">One point per logged step: the loss and PSNR of that step's batch \
             (stage 2: one patch, so a patch that is mostly background scores high); dots: the \
             validation view.</p>\n",
        );
        self.body.push_str("<div class=\"charts\">\n");
        for svg in charts {
            self.body.push_str(svg);
            self.body.push('\n');
        }
        self.body.push_str("</div>\n");
    }

    /// The turntable strip.
    pub fn turntable(&mut self, strip: &Path, what: &str, frames: usize) -> Result<()> {
        self.h2("Turntable, relit by a moving point light");
        let _ = writeln!(
            self.body,
            "<div class=\"turntable\">{}</div><p class=\"cap\">{} frames of {}: the camera \
             circles the object about the capture's up axis; a point light with the learned \
             flash's intensity, 40° up, sweeps from 55° left of the camera to 55° right.</p>",
            png_img(strip, "turntable")?,
            frames,
            escape(what)
        );
        Ok(())
    }

    /// The run's config (`RUN/config.toml`).
    pub fn config(&mut self, path: &Path) {
        self.h2("Config");
        match std::fs::read_to_string(path) {
            Ok(text) => {
                let _ = writeln!(
                    self.body,
                    "<p class=\"cap\">{}</p><pre>{}</pre>",
                    escape(&path.display().to_string()),
                    escape(&text)
                );
            }
            Err(e) => self.note(&format!("cannot read {}: {e}", path.display())),
        }
    }

    /// Writes the page atomically (a temporary file beside it, then a rename).
    pub fn write(&self, out: &Path) -> Result<()> {
        let contents: Vec<String> = self
            .sections
            .iter()
            .map(|(id, t)| format!("<a href=\"#{id}\">{}</a>", escape(t)))
            .collect();
        let html = format!(
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
             <meta name=\"generator\" content=\"{GENERATOR}\"><title>{t}</title><style>{STYLE}</style></head>\n\
             <body><h1>{t}</h1>\n<p class=\"cap\">{}</p>\n{}</body></html>\n",
            contents.join(" · "),
            self.body,
            t = escape(&self.title)
        );
        let tmp = out.with_extension("html.tmp");
        std::fs::write(&tmp, html).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, out).with_context(|| format!("cannot write {}", out.display()))?;
        Ok(())
    }
}

/// The `generator` of the page's `<meta>`: what marks an HTML file as a report iron wrote (and
/// may overwrite).
pub const GENERATOR: &str = "iron report";

/// Whether `path` is a page [`Page::write`] wrote: its head names [`GENERATOR`].
pub fn is_report_page(path: &Path) -> bool {
    let Ok(mut file) = std::fs::File::open(path) else {
        return false;
    };
    let mut head = vec![0u8; 4096];
    let n = std::io::Read::read(&mut file, &mut head).unwrap_or(0);
    String::from_utf8_lossy(&head[..n]).contains(&format!(
        "<meta name=\"generator\" content=\"{GENERATOR}\">"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escape_leaves_no_markup() {
        assert_eq!(
            escape("<a href=\"x\">&'"),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;"
        );
    }
}

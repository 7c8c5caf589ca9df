//! Progress bars for long library work (indexing a split, forecasting a split):
//! drawn on stderr when it is a terminal, hidden otherwise.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar over `len` items labelled `what`.
pub fn bar(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} [{{elapsed_precise}}<{{eta_precise}}] {{per_sec}}"
        ))
        .expect("valid template"),
    );
    bar
}

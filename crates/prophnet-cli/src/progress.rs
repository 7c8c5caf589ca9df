//! The command line's progress bars (indicatif): drawn on stderr when it is a
//! terminal, hidden otherwise.

use indicatif::{ProgressBar, ProgressStyle};

pub fn progress_bar(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} [{{elapsed_precise}}<{{eta_precise}}] {{per_sec}}"
        ))
        .expect("valid template"),
    );
    bar
}

//! Progress bars for long work.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar counting `total` items of `what`.
pub fn bar(total: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>12} [{bar:40}] {pos}/{len} {msg} ({per_sec}, eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

/// Pipeline progress as indicatif bars, one per stage, stacked while they run.
#[derive(Debug, Default)]
pub struct Bars {
    multi: indicatif::MultiProgress,
}

impl rci_pipeline::Progress for Bars {
    fn stage(&self, name: &str, total: u64) -> Box<dyn rci_pipeline::StageProgress + '_> {
        Box::new(StageBar(self.multi.add(bar(total, name))))
    }
}

struct StageBar(ProgressBar);

impl rci_pipeline::StageProgress for StageBar {
    fn set(&self, pos: u64) {
        self.0.set_position(pos);
    }

    fn set_total(&self, total: u64) {
        self.0.set_length(total);
    }

    fn message(&self, msg: String) {
        self.0.set_message(msg);
    }

    fn finish(&self) {
        self.0.finish_and_clear();
    }
}

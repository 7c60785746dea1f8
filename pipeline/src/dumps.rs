//! `--dump-before PASS` and `--dump-after PASS`: the IR text around named passes, in the
//! spirit of rustc's MIR dumps. The names are checked against the pipeline that will run
//! before anything runs, so a typo or a pass another board runs is an error naming this
//! pipeline's passes.

use crate::{Result, bad};
use trellis_ir::Graph;
use trellis_passes::PassObserver;

/// Collects the IR around the passes it names.
#[derive(Default)]
pub struct Dumps {
    before: Vec<String>,
    after: Vec<String>,
    text: String,
}

impl Dumps {
    /// Dumps before the passes in `before` and after those in `after`.
    pub fn new(before: &[String], after: &[String]) -> Dumps {
        Dumps {
            before: before.to_vec(),
            after: after.to_vec(),
            text: String::new(),
        }
    }

    /// Checks every name against `pipeline`, the passes that will run, in order.
    pub fn check(&self, pipeline: &[&str]) -> Result<()> {
        for (flag, names) in [
            ("--dump-before", &self.before),
            ("--dump-after", &self.after),
        ] {
            for n in names {
                if pipeline.contains(&n.as_str()) {
                    continue;
                }
                let elsewhere = match trellis_passes::pass_info(n) {
                    Some(_) => " (it is a pass of other boards' pipelines)",
                    None => "",
                };
                return Err(bad(format!(
                    "{flag} {n}: no such pass in this pipeline{elsewhere} (passes: {})",
                    pipeline.join(", ")
                )));
            }
        }
        Ok(())
    }

    /// The IR text collected so far.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// Takes the text collected so far.
    pub fn take(&mut self) -> String {
        std::mem::take(&mut self.text)
    }

    fn dump(&mut self, when: &str, pass: &str, g: &Graph) {
        self.text += &format!("// IR {when} {pass}\n");
        self.text += &trellis_ir::print(g);
    }
}

impl PassObserver for Dumps {
    fn before(&mut self, pass: &str, g: &Graph) {
        if self.before.iter().any(|d| d == pass) {
            self.dump("before", pass, g);
        }
    }

    fn after(&mut self, pass: &str, g: &Graph) {
        if self.after.iter().any(|d| d == pass) {
            self.dump("after", pass, g);
        }
    }
}

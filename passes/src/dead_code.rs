//! `dead-code`: removes nodes none of whose outputs reaches a graph output.

use crate::{Pass, PassError};
use trellis_ir::Graph;

/// Removes unused nodes.
pub struct DeadCode;

impl Pass for DeadCode {
    fn name(&self) -> &'static str {
        "dead-code"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        Ok(g.remove_dead_nodes() > 0)
    }
}

//! `annotate-datatypes`: every value the streamlined graph provably holds integers in —
//! products, pools, transposes, unfoldings of integers — gets the narrowest FINN data type
//! of its range as its annotation, as FINN's `InferDataTypes` does (qonnx's `Im2Col`
//! reads its input's type; FINN's hardware layers size their streams by them). Values
//! already annotated keep theirs. Numerics: none (annotations only).

use super::{integer, integer_ranges};
use crate::{Pass, PassError};
use trellis_ir::Graph;

/// Annotates the integer values of a streamlined graph.
pub struct AnnotateDatatypes;

impl Pass for AnnotateDatatypes {
    fn name(&self) -> &'static str {
        "annotate-datatypes"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        let ranges = integer_ranges(g);
        for v in g.live_values() {
            if g.value(v).quant.is_some() || g.producer(v).is_none() {
                continue;
            }
            let Some(&(lo, hi)) = ranges.get(&v) else {
                continue;
            };
            if let Some(d) = super::int_type(lo as f64, hi as f64) {
                g.value_mut(v).quant = Some(integer(d));
                changed = true;
            }
        }
        Ok(changed)
    }
}

//! Properties of random graphs (`trellis_fuzz::graph`), on stable Rust in CI: shape
//! inference against the ONNX specification's formulas and the interpreter's actual
//! output shapes, export → import identity, and thread-count independence of the bits.

use proptest::prelude::*;
use trellis_fuzz::graph::RandomGraph;

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn random_graphs_keep_every_property(bytes in proptest::collection::vec(any::<u8>(), 0..2000)) {
        let mut u = arbitrary::Unstructured::new(&bytes);
        let g = RandomGraph::generate(&mut u).expect("every byte string gives a graph");
        g.check();
    }
}

//! Compiling a graph for a board up to its bundle without calibration data, for the
//! performance models' checks: the same passes as `trellis compile`, with stand-in
//! ranges where an integer precision needs statistics (a performance model reads the
//! graph's shapes and placement, never its values).

use std::collections::BTreeSet;
use trellis_backends::target::{AccuracyEstimate, CommonReport, EmitInput, Performance, Request};
use trellis_backends::{Board, Precision};
use trellis_ir::Graph;
use trellis_passes::calibrate::Calibration;
use trellis_passes::quantize::QuantizeOptions;
use trellis_passes::{NoObserver, PassManager};

/// A graph compiled for a board up to `emit`.
pub struct Compiled {
    /// The board.
    pub board: Board,
    /// The precision built.
    pub precision: Precision,
    /// The graph `emit` receives.
    pub graph: Graph,
    /// The stand-in statistics (integer precisions).
    pub calibration: Option<Calibration>,
    /// The quantisation options.
    pub options: QuantizeOptions,
}

/// Canonicalises, legalises, quantises (integer precisions: every value in [-4, 4]) and
/// lowers `g` for `board` at `precision`, as the board's target does.
pub fn compile(board: &str, precision: &str, mut g: Graph) -> Compiled {
    let board = trellis_backends::boards::find(board).unwrap();
    let target = trellis_backends::target_of(&board);
    let precision = Precision::parse(precision).unwrap();
    let obs = &mut NoObserver;
    trellis_passes::canonicalize().run(&mut g, obs).unwrap();
    let legal = target.legalize(&board, precision, &Request::default(), &BTreeSet::new());
    PassManager::new(legal).run(&mut g, obs).unwrap();
    let options = QuantizeOptions {
        method: target.default_method(&board, precision),
        ..Default::default()
    };
    let calibration = precision.is_integer().then(|| {
        let inputs: BTreeSet<_> = g.inputs().iter().copied().collect();
        let values: Vec<_> = g
            .values()
            .filter(|(_, v)| v.constant().is_none())
            .map(|(id, v)| (v.name.clone(), -4.0, 4.0, inputs.contains(&id)))
            .collect();
        Calibration::from_extremes(values)
    });
    if let Some(cal) = &calibration {
        let scheme = target.scheme(&board, precision);
        for p in scheme.passes(cal, options.clone()) {
            p.run(&mut g).unwrap();
        }
    }
    PassManager::new(target.lower(&board, precision))
        .run(&mut g, obs)
        .unwrap();
    Compiled {
        board,
        precision,
        graph: g,
        calibration,
        options,
    }
}

/// The performance the board's bundle reports for a compiled graph (`Target::emit`).
pub fn emit_performance(c: &Compiled) -> Performance {
    let target = trellis_backends::target_of(&c.board);
    let common = CommonReport {
        board: c.board.name.clone(),
        target: target.name(),
        model: c.graph.name.clone(),
        precision: c.precision.name(),
        scheme: target.scheme(&c.board, c.precision).name(),
        passes: vec![],
        accuracy_estimate: AccuracyEstimate::Float {
            note: String::new(),
        },
        keep_float: BTreeSet::new(),
        legalisation: None,
        separated_scales: vec![],
    };
    let bundle = target
        .emit(&EmitInput {
            board: &c.board,
            request: &Request::default(),
            precision: c.precision,
            graph: &c.graph,
            calibration: c.calibration.as_ref(),
            quantize: &c.options,
            common: &common,
        })
        .unwrap();
    bundle
        .report
        .performance()
        .unwrap_or_else(|| panic!("{} predicts no performance", c.board.name))
        .clone()
}

//! Matrix products with one summation order on every CPU.
//!
//! `C = A · B` (or `C += A · B`) for `f32` (every float convolution and matrix product) and
//! `f64` (the exact integer accumulations of the quantised kernels). Each element of `C` is
//! computed by the same sequence of IEEE operations whatever the instruction set, the tile
//! sizes or the thread count:
//!
//! ```text
//! c = (accumulate ? c : 0);  for p in 0..k { c = fma(a[i][p], b[p][j], c) }
//! ```
//!
//! with one rounding per step ([`crate::mac`]: the FMA instruction, or its exact software
//! form at the portable level; the f64 sums are exact either way). Vectors run across columns of `C` — each lane is a
//! different output element — and a reduction is never split between lanes, tiles or
//! threads: work is divided over blocks of `C`, and a depth block's partial sums are kept in
//! `C` itself, so continuing from them is the same sequence as never stopping.
//!
//! The layout follows Goto & van de Geijn's for `B`: each task packs its slice of `B`
//! into panels of `NR` columns per depth block (from a matrix, or row by row from a
//! convolution's padded input: [`BSource`]), and an `MR × NR` register tile accumulates
//! along the depth, broadcasting one element of each of its `MR` rows of `A` per depth,
//! read in place (the weights are not packed: the tile's loads are the same either way).
//! A product of fewer rows than a tile with row-major `B` runs row by row instead
//! ([`rows_direct`]). The tile is generic Rust compiled once per instruction-set level
//! ([`crate::isa`]) with that level's tile shape.

use crate::isa::{self, Isa};
#[cfg(target_arch = "x86_64")]
use crate::mac::Fused;
use crate::mac::{Mac, Portable};
use rayon::prelude::*;
use std::cell::RefCell;
use std::ops::{Add, Mul};

/// Depth of one packed block of `B` (and of the register tile's inner loop).
const KC: usize = 256;
/// Columns per task (rounded to the tile width).
const NC: usize = 256;
/// Rows per task (rounded to the tile height).
const MC: usize = 128;

/// An element the products run in.
pub(crate) trait Elem:
    Copy + Send + Sync + Add<Output = Self> + Mul<Output = Self> + PartialEq + 'static
{
    /// Additive identity.
    const ZERO: Self;
    /// `acc + a · b` as the products accumulate in this type with multiply-accumulate `M`.
    fn mac<M: Mac>(acc: Self, a: Self, b: Self) -> Self;
    /// The compiled tile loop for an instruction-set level.
    fn kernel(isa: Isa) -> Kernel<Self>;
    /// Runs `f` on this thread's packing buffer of at least `len` elements.
    fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
}

/// One compiled tile loop: its tile shape, the function running a block of tiles and the
/// one packing `B` into its panels.
#[derive(Clone, Copy)]
pub(crate) struct Kernel<T> {
    mr: usize,
    nr: usize,
    run: unsafe fn(&Block<T>),
    pack_b: unsafe fn(&PanelSource<T>, *mut T),
    pack_rows: unsafe fn(&RowsSource<T>, *mut T),
    rows_direct: unsafe fn(&Direct<T>),
}

/// A product of few rows ([`rows_direct`]).
pub(crate) struct Direct<T> {
    m: usize,
    k: usize,
    n: usize,
    a: Mat<T>,
    /// `B`, columns contiguous.
    b: Mat<T>,
    c: *mut T,
    ldc: usize,
    accumulate: bool,
}

/// `C = A · B` (or `+=`) for a `C` of fewer rows than a register tile and a `B` with
/// contiguous rows (a fully connected layer on one sample): for each depth, the row of
/// `B` times one element of `A` is accumulated into the row of `C`, vectorised along the
/// row. Each element still takes `c = fma(a[i][p], b[p][j], c)` for `p` in order, and `B`
/// is read once instead of being packed first (which cost as much as the product).
///
/// # Safety
/// The operands must address what [`Direct`] describes (`b.cs == 1`).
#[inline(always)]
unsafe fn rows_direct<T: Elem, M: Mac>(d: &Direct<T>) {
    for i in 0..d.m {
        // SAFETY: row i of C, n elements.
        let c = unsafe { std::slice::from_raw_parts_mut(d.c.add(i * d.ldc), d.n) };
        if !d.accumulate {
            c.fill(T::ZERO);
        }
        for p in 0..d.k {
            // SAFETY: (i, p) lies inside A; row p of B holds n contiguous elements.
            let (av, row) = unsafe {
                (
                    *d.a.ptr.offset(i as isize * d.a.rs + p as isize * d.a.cs),
                    std::slice::from_raw_parts(d.b.ptr.offset(p as isize * d.b.rs), d.n),
                )
            };
            for (o, &bv) in c.iter_mut().zip(row) {
                *o = T::mac::<M>(*o, av, bv);
            }
        }
    }
}

/// The part of a [`BSource::Rows`] operand one packing covers: `cols` columns from `col0`
/// of the rows whose offsets are given.
pub(crate) struct RowsSource<'a, T> {
    base: *const T,
    offsets: &'a [usize],
    col0: usize,
    cols: usize,
}

/// [`pack_b`] for a [`RowsSource`]: the same panels, each row read from its own start.
///
/// # Safety
/// Every row must hold `col0 + cols` elements from its offset; `dst` must hold
/// `⌈cols / NR⌉ · rows · NR` elements.
#[inline(always)]
unsafe fn pack_rows<T: Elem, const NR: usize>(src: &RowsSource<T>, dst: *mut T) {
    let (kc, panels) = (src.offsets.len(), src.cols.div_ceil(NR));
    let full = src.cols / NR;
    for (p, &off) in src.offsets.iter().enumerate() {
        // SAFETY: the row's first wanted column.
        let row = unsafe { src.base.add(off + src.col0) };
        for jp in 0..full {
            // SAFETY: NR contiguous columns of the row; depth p of panel jp inside dst.
            unsafe {
                *(dst.add((jp * kc + p) * NR) as *mut [T; NR]) =
                    *(row.add(jp * NR) as *const [T; NR])
            };
        }
        if full < panels {
            let mut v = [T::ZERO; NR];
            for (j, e) in v.iter_mut().enumerate().take(src.cols - full * NR) {
                // SAFETY: a column of the row before col0 + cols.
                *e = unsafe { *row.add(full * NR + j) };
            }
            // SAFETY: depth p of the last panel.
            unsafe { *(dst.add((full * kc + p) * NR) as *mut [T; NR]) = v };
        }
    }
}

/// The part of an operand one panel packs: `rows × cols` of `b` from `(row0, col0)`.
pub(crate) struct PanelSource<T> {
    b: Mat<T>,
    row0: usize,
    rows: usize,
    col0: usize,
    cols: usize,
}

/// Packs a [`PanelSource`] into `NR`-column panels of `rows × NR` (zeros past the last
/// column), reading `B` a row at a time so a contiguous row is read in one pass.
///
/// # Safety
/// The source must lie inside `B`; `dst` must hold `⌈cols / NR⌉ · rows · NR` elements.
#[inline(always)]
unsafe fn pack_b<T: Elem, const NR: usize>(src: &PanelSource<T>, dst: *mut T) {
    let b = src.b;
    let (kc, panels) = (src.rows, src.cols.div_ceil(NR));
    if b.rs == 1 && b.cs != 1 {
        // A transposed B (a fully connected layer's [N, K] weights): its columns are
        // contiguous, so read each along the depth and write it down its panel, rather
        // than a row at a time across columns thousands of elements apart (a page per
        // element).
        for jp in 0..panels {
            // SAFETY: panel jp inside dst.
            let d = unsafe { dst.add(jp * kc * NR) };
            let width = (src.cols - jp * NR).min(NR);
            for j in 0..NR {
                if j >= width {
                    for p in 0..kc {
                        // SAFETY: depth p, column j of the panel.
                        unsafe { *d.add(p * NR + j) = T::ZERO };
                    }
                    continue;
                }
                // SAFETY: column col0 + jp·NR + j of B from depth row0.
                let col = unsafe {
                    b.ptr
                        .offset((src.col0 + jp * NR + j) as isize * b.cs + src.row0 as isize)
                };
                for p in 0..kc {
                    // SAFETY: depth p of the column; depth p, column j of the panel.
                    unsafe { *d.add(p * NR + j) = *col.add(p) };
                }
            }
        }
        return;
    }
    for p in 0..kc {
        // SAFETY: row row0 + p of B, from column col0.
        let row = unsafe {
            b.ptr
                .offset((src.row0 + p) as isize * b.rs + src.col0 as isize * b.cs)
        };
        for jp in 0..panels {
            // SAFETY: depth p of panel jp inside dst.
            let d = unsafe { dst.add((jp * kc + p) * NR) };
            let width = (src.cols - jp * NR).min(NR);
            let first = (jp * NR) as isize;
            if width == NR && b.cs == 1 {
                // SAFETY: NR contiguous columns of the row lie inside B.
                unsafe { *(d as *mut [T; NR]) = *(row.offset(first) as *const [T; NR]) };
                continue;
            }
            let mut v = [T::ZERO; NR];
            for (j, e) in v.iter_mut().enumerate().take(width) {
                // SAFETY: column first + j < cols of the row lies inside B.
                *e = unsafe { *row.offset((first + j as isize) * b.cs) };
            }
            // SAFETY: as above.
            unsafe { *(d as *mut [T; NR]) = v };
        }
    }
}

/// A block of tiles for one depth slice: `rows × cols` of `C` from `A` (read in place)
/// and packed `B`.
pub(crate) struct Block<T> {
    kc: usize,
    /// `A` from the block's first row and depth: its `rows` rows are read in place, a
    /// register tile broadcasting one element of each of its rows per depth (nothing gains
    /// from packing them: a tile's loads are the same either way, and packing `A` cost a
    /// pass over the weights per call — as much as the product on small planes).
    a: Mat<T>,
    /// Packed `B` panels of this depth slice, `kc × NR` each, back to back.
    b: *const T,
    c: *mut T,
    ldc: usize,
    rows: usize,
    cols: usize,
    /// Continue from `C` (else start from zero).
    load: bool,
}

/// A read-only matrix operand: pointer, row stride and column stride (in elements).
#[derive(Clone, Copy)]
pub(crate) struct Mat<T> {
    /// First element.
    pub ptr: *const T,
    /// Elements between rows.
    pub rs: isize,
    /// Elements between columns.
    pub cs: isize,
}

/// Raw pointers handed to worker threads; the caller guarantees disjoint writes.
#[derive(Clone, Copy)]
struct Shared<T>(T);
// SAFETY: used only for pointers into buffers that outlive the parallel section, read
// concurrently or written at disjoint elements.
unsafe impl<T> Send for Shared<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for Shared<T> {}

impl<T: Copy> Shared<T> {
    /// The pointer (a method, so that closures capture the whole `Shared`).
    fn get(&self) -> T {
        self.0
    }
}

/// Where `B` comes from.
#[derive(Clone, Copy)]
pub(crate) enum BSource<'a, T> {
    /// A strided matrix.
    Mat(Mat<T>),
    /// Row `p` starts at `base + offsets[p]` and its columns are contiguous: a
    /// convolution's implicit im2col, each depth a tap of the padded input shifted by a
    /// fixed offset.
    Rows {
        /// The buffer the rows lie in.
        base: *const T,
        /// Each row's first element, from `base`.
        offsets: &'a [usize],
    },
}

/// `C (m×n, row stride ldc, unit column stride) = A (m×k) · B (k×n)`, or `+=` when
/// `accumulate`. Parallel over the current rayon pool when `parallel` and the product is
/// large enough to pay for it; the result is the same either way, and the same whichever
/// form `B` is given in.
///
/// # Safety
/// `a` and `b` must address matrices of the stated shapes and strides (for
/// [`BSource::Rows`], `offsets` has `k` entries and each row `n` elements), `c` an `m × n`
/// matrix with row stride `ldc` that aliases neither.
pub(crate) unsafe fn gemm<T: Elem>(
    (m, k, n): (usize, usize, usize),
    a: Mat<T>,
    b: BSource<'_, T>,
    c: *mut T,
    ldc: usize,
    accumulate: bool,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                // SAFETY: row i of C lies within the caller's matrix.
                unsafe { std::slice::from_raw_parts_mut(c.add(i * ldc), n).fill(T::ZERO) };
            }
        }
        return;
    }
    let kern = T::kernel(isa::active());
    let (mr, nr) = (kern.mr, kern.nr);
    if let BSource::Mat(bm) = b
        && m < mr
        && bm.cs == 1
    {
        let direct = Direct {
            m,
            k,
            n,
            a,
            b: bm,
            c,
            ldc,
            accumulate,
        };
        // SAFETY: forwarded from the caller; B's columns are contiguous.
        unsafe { (kern.rows_direct)(&direct) };
        return;
    }
    let par = parallel && m * n * k >= 1 << 21 && rayon::current_num_threads() > 1;
    // Blocks of about MC × NC, balanced so no block is a sliver, in whole tiles.
    let balanced = |len: usize, target: usize, tile: usize| {
        let blocks = len.div_ceil(target);
        len.div_ceil(blocks).div_ceil(tile) * tile
    };
    // In parallel, narrower column blocks so that every thread gets several (splitting
    // columns repacks nothing; splitting rows would repack B).
    let nc_target = if par {
        (n / (4 * rayon::current_num_threads())).clamp(4 * nr, NC)
    } else {
        NC
    };
    let (mc, nc) = (balanced(m, MC, mr), balanced(n, nc_target, nr));
    let (row_blocks, col_blocks) = (m.div_ceil(mc), n.div_ceil(nc));
    let (a, b, c) = (Shared(a), Shared(b), Shared(c));
    let task = |t: usize| {
        let (r0, c0) = ((t / col_blocks) * mc, (t % col_blocks) * nc);
        let (rows, cols) = ((m - r0).min(mc), (n - c0).min(nc));
        let col_panels = cols.div_ceil(nr);
        let (a, b, c) = (a.get(), b.get(), c.get());
        T::with_scratch(KC * col_panels * nr, |bpack| {
            for pc in (0..k).step_by(KC) {
                let kc = (k - pc).min(KC);
                let dst = bpack.as_mut_ptr();
                match b {
                    BSource::Mat(b) => {
                        let src = PanelSource {
                            b,
                            row0: pc,
                            rows: kc,
                            col0: c0,
                            cols,
                        };
                        // SAFETY: the source lies inside B; bpack holds col_panels · kc · NR.
                        unsafe { (kern.pack_b)(&src, dst) };
                    }
                    BSource::Rows { base, offsets } => {
                        let src = RowsSource {
                            base,
                            offsets: &offsets[pc..pc + kc],
                            col0: c0,
                            cols,
                        };
                        // SAFETY: as above.
                        unsafe { (kern.pack_rows)(&src, dst) };
                    }
                }
                let block = Block {
                    kc,
                    a: Mat {
                        // SAFETY: (r0, pc) is inside A.
                        ptr: unsafe { a.ptr.offset(r0 as isize * a.rs + pc as isize * a.cs) },
                        ..a
                    },
                    b: bpack.as_ptr(),
                    // SAFETY: (r0, c0) is inside C.
                    c: unsafe { c.add(r0 * ldc + c0) },
                    ldc,
                    rows,
                    cols,
                    load: accumulate || pc > 0,
                };
                // SAFETY: the block's pointers address what `Block` promises; tasks write
                // disjoint blocks of C.
                unsafe { (kern.run)(&block) };
            }
        });
    };
    let tasks = row_blocks * col_blocks;
    if par {
        (0..tasks).into_par_iter().for_each(task);
    } else {
        (0..tasks).for_each(task);
    }
}

/// Runs every tile of a block: `NR`-column panels outside (one stays in L1), `MR`-row
/// panels inside.
///
/// # Safety
/// The block's pointers must address what [`Block`] describes.
#[inline(always)]
unsafe fn run_block<T: Elem, M: Mac, const MR: usize, const NR: usize>(blk: &Block<T>) {
    let (col_panels, row_panels) = (blk.cols.div_ceil(NR), blk.rows.div_ceil(MR));
    for jp in 0..col_panels {
        // SAFETY: panel jp of the packed B.
        let b = unsafe { blk.b.add(jp * blk.kc * NR) };
        let width = (blk.cols - jp * NR).min(NR);
        for ip in 0..row_panels {
            let height = (blk.rows - ip * MR).min(MR);
            // The tile's rows of A; past the last row, the last stands in (its results
            // are dropped).
            let a: [*const T; MR] = std::array::from_fn(|i| {
                let r = (ip * MR + i.min(height - 1)) as isize;
                // SAFETY: row r of the block lies inside A.
                unsafe { blk.a.ptr.offset(r * blk.a.rs) }
            });
            let acs = blk.a.cs;
            // SAFETY: tile (ip, jp) of C.
            let c = unsafe { blk.c.add(ip * MR * blk.ldc + jp * NR) };
            if height == MR && width == NR {
                // SAFETY: a full tile inside C.
                unsafe { tile::<T, M, MR, NR>(blk.kc, (a, acs), b, c, blk.ldc, blk.load) };
            } else {
                // An edge tile runs on a copy: the same operations on the valid elements.
                let mut buf = [[T::ZERO; NR]; MR];
                for i in 0..height {
                    for j in 0..width {
                        if blk.load {
                            // SAFETY: (i, j) < (height, width) lies inside C.
                            buf[i][j] = unsafe { *c.add(i * blk.ldc + j) };
                        }
                    }
                }
                // SAFETY: buf is a full MR × NR tile with row stride NR.
                unsafe {
                    tile::<T, M, MR, NR>(blk.kc, (a, acs), b, buf.as_mut_ptr().cast(), NR, blk.load)
                };
                for i in 0..height {
                    for j in 0..width {
                        // SAFETY: as above.
                        unsafe { *c.add(i * blk.ldc + j) = buf[i][j] };
                    }
                }
            }
        }
    }
}

/// One `MR × NR` register tile: `c = fma(a, b, c)` along `kc`.
///
/// # Safety
/// Each of the `MR` rows of `a` holds `kc` values `cs` apart, `b` `kc × NR` packed
/// values, `c` an `MR × NR` tile (row stride `ldc`).
#[inline(always)]
unsafe fn tile<T: Elem, M: Mac, const MR: usize, const NR: usize>(
    kc: usize,
    (a, cs): ([*const T; MR], isize),
    b: *const T,
    c: *mut T,
    ldc: usize,
    load: bool,
) {
    let mut acc = [[T::ZERO; NR]; MR];
    if load {
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: row i of the tile.
            *row = unsafe { *(c.add(i * ldc) as *const [T; NR]) };
        }
    }
    for p in 0..kc {
        // SAFETY: depth p of the packed panels.
        let bv = unsafe { *(b.add(p * NR) as *const [T; NR]) };
        // SAFETY: depth p of each row of A.
        let av: [T; MR] = std::array::from_fn(|i| unsafe { *a[i].offset(p as isize * cs) });
        for i in 0..MR {
            for j in 0..NR {
                acc[i][j] = T::mac::<M>(acc[i][j], av[i], bv[j]);
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        // SAFETY: row i of the tile.
        unsafe { *(c.add(i * ldc) as *mut [T; NR]) = *row };
    }
}

/// The tile loops of one instruction-set level: the `f32` and `f64` tile shapes, compiled
/// with that level's target features.
macro_rules! level {
    ($module:ident, [$($feature:literal)?], $mac:ty, f32: ($mr32:literal, $nr32:literal), f64: ($mr64:literal, $nr64:literal)) => {
        #[allow(dead_code)]
        mod $module {
            use super::*;
            $(#[target_feature(enable = $feature)])?
            /// # Safety
            /// As [`run_block`]; the CPU must have the level's features.
            pub(super) unsafe fn f32_block(b: &Block<f32>) {
                // SAFETY: forwarded.
                unsafe { run_block::<f32, $mac, $mr32, $nr32>(b) }
            }
            $(#[target_feature(enable = $feature)])?
            /// # Safety
            /// As [`pack_b`]; the CPU must have the level's features.
            pub(super) unsafe fn f32_pack(s: &PanelSource<f32>, d: *mut f32) {
                // SAFETY: forwarded.
                unsafe { pack_b::<f32, $nr32>(s, d) }
            }
            $(#[target_feature(enable = $feature)])?
            /// # Safety
            /// As [`pack_b`]; the CPU must have the level's features.
            pub(super) unsafe fn f64_pack(s: &PanelSource<f64>, d: *mut f64) {
                // SAFETY: forwarded.
                unsafe { pack_b::<f64, $nr64>(s, d) }
            }
            $(#[target_feature(enable = $feature)])?
            /// # Safety
            /// As [`rows_direct`]; the CPU must have the level's features.
            pub(super) unsafe fn f32_direct(d: &Direct<f32>) {
                // SAFETY: forwarded.
                unsafe { rows_direct::<f32, $mac>(d) }
            }
            $(#[target_feature(enable = $feature)])?
            /// # Safety
            /// As [`pack_rows`]; the CPU must have the level's features.
            pub(super) unsafe fn f32_rows(s: &RowsSource<f32>, d: *mut f32) {
                // SAFETY: forwarded.
                unsafe { pack_rows::<f32, $nr32>(s, d) }
            }
            $(#[target_feature(enable = $feature)])?
            /// # Safety
            /// As [`rows_direct`]; the CPU must have the level's features.
            pub(super) unsafe fn f64_direct(d: &Direct<f64>) {
                // SAFETY: forwarded.
                unsafe { rows_direct::<f64, $mac>(d) }
            }
            $(#[target_feature(enable = $feature)])?
            /// # Safety
            /// As [`pack_rows`]; the CPU must have the level's features.
            pub(super) unsafe fn f64_rows(s: &RowsSource<f64>, d: *mut f64) {
                // SAFETY: forwarded.
                unsafe { pack_rows::<f64, $nr64>(s, d) }
            }
            $(#[target_feature(enable = $feature)])?
            /// # Safety
            /// As [`run_block`]; the CPU must have the level's features.
            pub(super) unsafe fn f64_block(b: &Block<f64>) {
                // SAFETY: forwarded.
                unsafe { run_block::<f64, $mac, $mr64, $nr64>(b) }
            }
            pub(super) const F32: (usize, usize) = ($mr32, $nr32);
            pub(super) const F64: (usize, usize) = ($mr64, $nr64);
        }
    };
}

level!(baseline, [], Portable, f32: (4, 8), f64: (4, 4));
#[cfg(target_arch = "x86_64")]
level!(v3, ["avx2,fma"], Fused, f32: (6, 16), f64: (6, 8));
#[cfg(target_arch = "x86_64")]
level!(v4, ["avx512f,avx512bw,avx512cd,avx512dq,avx512vl,avx2,fma"], Fused, f32: (6, 32), f64: (6, 16));

/// The pieces of one level's [`Kernel`] for one element type.
macro_rules! kernel_of {
    ($level:ident, $shape:ident, $block:ident, $pack_b:ident, $rows:ident, $direct:ident) => {
        Kernel {
            mr: $level::$shape.0,
            nr: $level::$shape.1,
            run: $level::$block,
            pack_b: $level::$pack_b,
            pack_rows: $level::$rows,
            rows_direct: $level::$direct,
        }
    };
}

thread_local! {
    static SCRATCH_F32: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    static SCRATCH_F64: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on `len` elements of this thread's scratch buffer in `key` (grown as needed and
/// kept for the next call; its contents are whatever the last user left).
///
/// The buffer is taken out of the thread-local for the call rather than borrowed: while `f`
/// waits inside a parallel loop, rayon may run another task on this thread (work
/// stealing) — another convolution of a calibration batch — and that task must find the
/// slot empty and use a fresh buffer, not a second borrow of this one. The larger buffer is
/// the one kept.
pub(crate) fn with<T: Copy, R>(
    key: &'static std::thread::LocalKey<RefCell<Vec<T>>>,
    zero: T,
    len: usize,
    f: impl FnOnce(&mut [T]) -> R,
) -> R {
    let mut v = key.with_borrow_mut(std::mem::take);
    if v.len() < len {
        v.resize(len, zero);
    }
    let r = f(&mut v[..len]);
    key.with_borrow_mut(|slot| {
        if slot.capacity() < v.capacity() {
            *slot = v;
        }
    });
    r
}

/// Columns of `C` one register tile of the active level's `f32` kernel covers: products
/// are computed in panels of this many columns, so a caller may shape `B` to fill them.
pub(crate) fn f32_tile_width() -> usize {
    f32::kernel(isa::active()).nr
}

impl Elem for f32 {
    const ZERO: f32 = 0.0;
    #[inline(always)]
    fn mac<M: Mac>(acc: f32, a: f32, b: f32) -> f32 {
        M::mac(acc, a, b)
    }
    fn kernel(isa: Isa) -> Kernel<f32> {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => kernel_of!(v4, F32, f32_block, f32_pack, f32_rows, f32_direct),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => kernel_of!(v3, F32, f32_block, f32_pack, f32_rows, f32_direct),
            _ => kernel_of!(baseline, F32, f32_block, f32_pack, f32_rows, f32_direct),
        }
    }
    fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
        with(&SCRATCH_F32, 0.0, len, f)
    }
}

impl Elem for f64 {
    const ZERO: f64 = 0.0;
    /// The f64 products are exact integer sums (the quantised kernels): no rounding to
    /// fuse, so a plain product and sum.
    #[inline(always)]
    fn mac<M: Mac>(acc: f64, a: f64, b: f64) -> f64 {
        acc + a * b
    }
    fn kernel(isa: Isa) -> Kernel<f64> {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => kernel_of!(v4, F64, f64_block, f64_pack, f64_rows, f64_direct),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => kernel_of!(v3, F64, f64_block, f64_pack, f64_rows, f64_direct),
            _ => kernel_of!(baseline, F64, f64_block, f64_pack, f64_rows, f64_direct),
        }
    }
    fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f64]) -> R) -> R {
        with(&SCRATCH_F64, 0.0, len, f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A kernel that waits inside a parallel loop can find rayon running another kernel
    /// on its thread (work stealing during a calibration batch); that inner kernel asks for
    /// the same thread's scratch while the outer one still uses it. It gets its own buffer
    /// (the outer one's values untouched), not a second borrow — which panicked with
    /// "RefCell already borrowed" in `compile` at four threads.
    #[test]
    fn scratch_is_reentrant_on_one_thread() {
        let outer = with(&SCRATCH_F32, 0.0, 8, |a| {
            a.fill(1.0);
            let inner = with(&SCRATCH_F32, 0.0, 16, |b| {
                b.fill(2.0);
                b.iter().sum::<f32>()
            });
            assert!(
                a.iter().all(|&v| v == 1.0),
                "the inner call wrote the outer buffer"
            );
            inner + a.iter().sum::<f32>()
        });
        assert_eq!(outer, 32.0 + 8.0);
        // the larger buffer is the one kept
        with(&SCRATCH_F32, 0.0, 0, |_| ());
        assert!(SCRATCH_F32.with_borrow(|v| v.len()) >= 16);
    }

    /// The defining sequence, one element at a time.
    fn naive(
        (m, k, n): (usize, usize, usize),
        a: &[f32],
        (ars, acs): (usize, usize),
        b: &[f32],
        (brs, bcs): (usize, usize),
        c: &mut [f32],
        accumulate: bool,
    ) {
        for i in 0..m {
            for j in 0..n {
                let mut s = if accumulate { c[i * n + j] } else { 0.0 };
                for p in 0..k {
                    s = libm::fmaf(a[i * ars + p * acs], b[p * brs + j * bcs], s);
                }
                c[i * n + j] = s;
            }
        }
    }

    use crate::tests::values;

    fn check(dims: (usize, usize, usize), trans: (bool, bool), accumulate: bool, par: bool) {
        let (m, k, n) = dims;
        let a = values(m * k, 1 + m as u32);
        let b = values(k * n, 7 + n as u32);
        let init = values(m * n, 3 + k as u32);
        let sa = if trans.0 { (1, m) } else { (k, 1) };
        let sb = if trans.1 { (1, k) } else { (n, 1) };
        let mut want = init.clone();
        naive(dims, &a, sa, &b, sb, &mut want, accumulate);
        for level in isa::available() {
            let mut got = init.clone();
            isa::with_cap(level, || {
                // SAFETY: the operands have the stated shapes and strides.
                unsafe {
                    gemm(
                        dims,
                        Mat {
                            ptr: a.as_ptr(),
                            rs: sa.0 as isize,
                            cs: sa.1 as isize,
                        },
                        BSource::Mat(Mat {
                            ptr: b.as_ptr(),
                            rs: sb.0 as isize,
                            cs: sb.1 as isize,
                        }),
                        got.as_mut_ptr(),
                        n,
                        accumulate,
                        par,
                    )
                }
            });
            let same = got
                .iter()
                .zip(&want)
                .all(|(g, w)| g.to_bits() == w.to_bits());
            assert!(same, "{level}: {dims:?} {trans:?} acc={accumulate} differs");
            if trans.1 {
                continue;
            }
            // The same B given row by row: rows stored in reverse order with gaps.
            let pitch = n + 3;
            let mut rows = vec![f32::NAN; k * pitch + 5];
            let offsets: Vec<usize> = (0..k).map(|p| 2 + (k - 1 - p) * pitch).collect();
            for (p, &o) in offsets.iter().enumerate() {
                rows[o..o + n].copy_from_slice(&b[p * n..(p + 1) * n]);
            }
            let mut got = init.clone();
            isa::with_cap(level, || {
                // SAFETY: each row holds n elements from its offset.
                unsafe {
                    gemm(
                        dims,
                        Mat {
                            ptr: a.as_ptr(),
                            rs: sa.0 as isize,
                            cs: sa.1 as isize,
                        },
                        BSource::Rows {
                            base: rows.as_ptr(),
                            offsets: &offsets,
                        },
                        got.as_mut_ptr(),
                        n,
                        accumulate,
                        par,
                    )
                }
            });
            let same = got
                .iter()
                .zip(&want)
                .all(|(g, w)| g.to_bits() == w.to_bits());
            assert!(same, "{level}: {dims:?} rows acc={accumulate} differs");
        }
    }

    #[test]
    fn every_level_computes_the_defining_sequence_bit_for_bit() {
        for &dims in &[
            (1, 1, 1),
            (3, 5, 7),
            (4, 8, 16),
            (6, 16, 16),
            (9, 300, 33),
            (8, 257, 32),
            (13, 513, 70),
            (130, 40, 300),
            (2, 1000, 1),
            (70, 300, 2),
            (130, 40, 5),
        ] {
            for trans in [(false, false), (true, false), (false, true), (true, true)] {
                for accumulate in [false, true] {
                    check(dims, trans, accumulate, false);
                }
            }
        }
        // Large enough to split over threads.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| check((150, 300, 700), (false, false), true, true));
    }

    #[test]
    fn every_tile_shape_computes_the_same_sequence() {
        // The wider levels' tile shapes, run here at the baseline: the tiling, not the
        // vector width, is what could change an order, and it does not.
        let (m, k, n) = (37, 300, 75);
        let a = values(m * k, 5);
        let b = values(k * n, 6);
        let mut want = vec![0f32; m * n];
        naive((m, k, n), &a, (k, 1), &b, (n, 1), &mut want, false);
        type Run = unsafe fn(&Block<f32>);
        let shapes: [(usize, usize, Run); 3] = [
            (4, 8, run_block::<f32, Portable, 4, 8>),
            (6, 16, run_block::<f32, Portable, 6, 16>),
            (8, 32, run_block::<f32, Portable, 8, 32>),
        ];
        for (mr, nr, run) in shapes {
            let mut got = vec![0f32; m * n];
            // A one-off driver with this kernel: pack B, then one block per depth slice.
            let cp = n.div_ceil(nr);
            for pc in (0..k).step_by(KC) {
                let kc = (k - pc).min(KC);
                let mut bp = vec![0f32; cp * kc * nr];
                for jp in 0..cp {
                    for p in 0..kc {
                        for j in 0..nr {
                            if jp * nr + j < n {
                                bp[jp * kc * nr + p * nr + j] = b[(pc + p) * n + jp * nr + j];
                            }
                        }
                    }
                }
                let blk = Block {
                    kc,
                    a: Mat {
                        ptr: a[pc..].as_ptr(),
                        rs: k as isize,
                        cs: 1,
                    },
                    b: bp.as_ptr(),
                    c: got.as_mut_ptr(),
                    ldc: n,
                    rows: m,
                    cols: n,
                    load: pc > 0,
                };
                // SAFETY: the block addresses the buffers above.
                unsafe { run(&blk) };
            }
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(g, w)| g.to_bits() == w.to_bits()),
                "tile {mr}×{nr} differs"
            );
        }
    }

    #[test]
    fn f64_sums_of_integers_are_exact() {
        let (m, k, n) = (5, 700, 19);
        let a: Vec<f64> = (0..m * k)
            .map(|i| ((i * 37) % 255) as f64 - 128.0)
            .collect();
        let b: Vec<f64> = (0..k * n)
            .map(|i| ((i * 11) % 255) as f64 - 127.0)
            .collect();
        let mut c = vec![0f64; m * n];
        // SAFETY: row-major operands of the stated shapes.
        unsafe {
            gemm(
                (m, k, n),
                Mat {
                    ptr: a.as_ptr(),
                    rs: k as isize,
                    cs: 1,
                },
                BSource::Mat(Mat {
                    ptr: b.as_ptr(),
                    rs: n as isize,
                    cs: 1,
                }),
                c.as_mut_ptr(),
                n,
                false,
                false,
            )
        };
        for i in 0..m {
            for j in 0..n {
                let want: i64 = (0..k)
                    .map(|p| a[i * k + p] as i64 * b[p * n + j] as i64)
                    .sum();
                assert_eq!(c[i * n + j], want as f64);
            }
        }
    }
}

//! Exact integer matrix products: int16 × int16 → int32.
//!
//! The quantised kernels accumulate `Σ w·x` over integer weights and offset integer
//! activations (for 8-bit schemes |w| ≤ 128 and |x − zp| ≤ 255). Integer sums do not
//! depend on their order, so every instruction-set level, tile shape and thread count
//! gives the same int32 — as long as no partial sum overflows, which the callers rule out
//! before calling ([`fits`]: `k · max|a| · max|b|` within int32, so that *every* partial sum
//! of every order fits).
//!
//! The operands are 16-bit and the depth runs in pairs: `A` is row-major with an even row
//! stride, so each 32-bit word of a row holds the two weights `a[i][2p]`, `a[i][2p+1]`;
//! `B` is held as [`PairRows`], pair row `p` of which holds, for every column `j`, the
//! word `(b[2p][j], b[2p+1][j])`, in panels of 32 columns. One `vpmaddwd` (or, with VNNI, one `vpdpwssd`) then multiplies
//! a broadcast word of `A` by a vector of `B` words and adds each lane's two products: 16
//! (AVX2) or 32 (AVX-512) multiply-adds per instruction, where the exact f64 products this
//! replaces did 4 or 8. The pair sum cannot overflow: both operands are at most 2^15 − 1
//! in magnitude ([`fits`] again).

use crate::isa::{self, Isa};
use rayon::prelude::*;

/// The largest magnitude an operand may have (so that a lane's pair sum fits int32).
pub(crate) const MAX_OPERAND: i64 = i16::MAX as i64;

/// Whether a product of depth `k` with operands of at most `max_a` and `max_b` in
/// magnitude runs exactly on the 16-bit kernels: both fit 16 bits and every partial sum,
/// in any order, fits int32.
pub(crate) fn fits(k: usize, max_a: i64, max_b: i64) -> bool {
    max_a <= MAX_OPERAND
        && max_b <= MAX_OPERAND
        && (k as i128) * (max_a as i128) * (max_b as i128) <= i32::MAX as i128
}

/// Rows of `A` are padded to a multiple of this (the tallest tile), with zero rows.
pub(crate) const ROW_ALIGN: usize = 8;
/// Columns of one panel of [`PairRows`] (the widest tile).
const PANEL: usize = 32;

/// An int16 matrix `B` (`k × n`) as `⌈k/2⌉` pair rows of 32-bit words, word `j` of pair
/// row `p` holding `b[2p][j]` in its low half and `b[2p+1][j]` (0 past the last row) in
/// its high half, stored in panels of 32 columns: panel `jp` holds its columns' words of
/// every pair row, one row of 32 words after another, so that a tile walking down the
/// depth reads memory in sequence. Columns past `n` are zero words.
#[derive(Clone, Debug)]
pub(crate) struct PairRows {
    /// Pair rows (`⌈k/2⌉`).
    pub pairs: usize,
    /// Columns.
    pub n: usize,
    /// `⌈n/32⌉` panels of `pairs × 32` words.
    words: Vec<i32>,
}

thread_local! {
    /// The words of the last [`PairRows`] dropped on this thread, kept for the next.
    static SPARE: std::cell::RefCell<Vec<i32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl Drop for PairRows {
    fn drop(&mut self) {
        let words = std::mem::take(&mut self.words);
        SPARE.with(|s| {
            let mut s = s.borrow_mut();
            if words.capacity() > s.capacity() {
                *s = words;
            }
        });
    }
}

impl PairRows {
    /// Builds `B` from a function that writes pair row `p` (`0 ≤ p < ⌈k/2⌉`: the words of
    /// rows `2p` and `2p + 1`, see [`pair`]) into a slice of `n` words; pair rows are
    /// filled in parallel when `parallel`.
    pub fn build(
        k: usize,
        n: usize,
        parallel: bool,
        line: impl Fn(usize, &mut [i32]) + Sync,
    ) -> PairRows {
        let pairs = k.div_ceil(2);
        let panels = n.div_ceil(PANEL);
        // This thread's buffer from an earlier product (resident pages, no fresh zeroed
        // memory from the system); every word is written below or zeroed here.
        let mut words = SPARE.with(|s| std::mem::take(&mut *s.borrow_mut()));
        words.clear();
        words.resize(panels * pairs * PANEL, 0);
        let out = Shared(words.as_mut_ptr());
        let fill = |p: usize| {
            let mut words = vec![0i32; panels * PANEL];
            line(p, &mut words[..n]);
            for (jp, chunk) in words.chunks(PANEL).enumerate() {
                // SAFETY: row p of panel jp lies inside `words`, and pair row p is written
                // by this call alone.
                unsafe {
                    std::ptr::copy_nonoverlapping(
                        chunk.as_ptr(),
                        out.get().add((jp * pairs + p) * PANEL),
                        PANEL,
                    )
                };
            }
        };
        if parallel && pairs > 1 {
            (0..pairs).into_par_iter().for_each(fill);
        } else {
            (0..pairs).for_each(fill);
        }
        PairRows { pairs, n, words }
    }

    /// Column `j`'s word of pair row 0; pair row `p` is `p · PANEL` words further. Column
    /// `j` and the columns after it up to its panel's end share that row stride.
    fn column(&self, j: usize) -> *const i32 {
        self.words[(j / PANEL) * self.pairs * PANEL + j % PANEL..].as_ptr()
    }
}

isa::by_level!(
    /// `dst[j] = pair(lo[j], hi[j])`.
    pub(crate) fn interleave(dst: &mut [i32], lo: &[i16], hi: &[i16]) => interleave_body
);

#[inline(always)]
fn interleave_body(dst: &mut [i32], lo: &[i16], hi: &[i16]) {
    for ((d, &l), &h) in dst.iter_mut().zip(lo).zip(hi) {
        *d = pair(l, h);
    }
}

/// The word holding `lo` in its low half and `hi` in its high half.
#[inline(always)]
pub(crate) fn pair(lo: i16, hi: i16) -> i32 {
    (lo as u16 as u32 | ((hi as u16 as u32) << 16)) as i32
}

/// `C (m × n, row-major, contiguous) = A · B` where `A` is `rows × k2` int16, row-major
/// with even stride `k2 = 2 · b.pairs` and `rows ≥ m` a multiple of [`ROW_ALIGN`] (rows
/// past `m` are ignored). Parallel over the current rayon pool when `parallel` and the
/// product is large enough; the result is the same either way.
///
/// `finish(i, run)` is applied to each run of finished sums of row `i` while it is still
/// in cache (the requantisation of a layer), or the sums are left as they are when it is
/// `None`.
///
/// The caller guarantees [`fits`] for the operands.
pub(crate) fn gemm(
    m: usize,
    a: &[i16],
    b: &PairRows,
    c: &mut [i32],
    parallel: bool,
    finish: Option<Finish>,
) {
    let n = b.n;
    if n > 0 && b.pairs > 0 {
        assert!(b.words.len() >= n.div_ceil(PANEL) * b.pairs * PANEL);
    }
    product(
        m,
        a,
        b.pairs,
        &[0],
        BView::Panels(b),
        n,
        c,
        parallel,
        finish,
    );
}

/// What is done to a row's finished sums: `finish(row, run)` (in place).
pub(crate) type Finish<'a> = &'a (dyn Fn(usize, &mut [i32]) + Sync);

/// The sum over kernel taps of shifted products: `C[i][j] = Σ_t Σ_p A[i][t][p] · B[p][j +
/// offs[t]]`, for a stride-1 convolution computed over a zero-padded input without an
/// im2col matrix. `B` is `pairs` rows of `stride` words, row-major (pair rows as in
/// [`PairRows`]: channels `2p`, `2p + 1`), and `stride` must reach every column a tile can
/// read: `stride ≥ ⌈n/32⌉·32 + max(offs)`. `A` is `rows × (2 · taps · pairs)` int16, tap
/// by tap, rows as for [`gemm`].
///
/// `finish` as for [`gemm`]. The caller guarantees [`fits`] for a depth of
/// `2 · taps · pairs`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_shifted(
    m: usize,
    a: &[i16],
    pairs: usize,
    offs: &[usize],
    words: &[i32],
    stride: usize,
    n: usize,
    c: &mut [i32],
    finish: Option<Finish>,
) {
    let reach = n.div_ceil(PANEL) * PANEL + offs.iter().max().copied().unwrap_or(0);
    assert!(
        stride >= reach && words.len() >= pairs * stride,
        "B is too small"
    );
    product(
        m,
        a,
        pairs,
        offs,
        BView::Rows { words, stride },
        n,
        c,
        true,
        finish,
    );
}

/// `B` as the tiles read it.
#[derive(Clone, Copy)]
enum BView<'a> {
    /// [`PairRows`] in panels.
    Panels(&'a PairRows),
    /// Pair rows one after another, `stride` words each.
    Rows { words: &'a [i32], stride: usize },
}

impl BView<'_> {
    /// Column `j`'s word of pair row 0 and the stride between pair rows.
    fn at(&self, j: usize) -> (*const i32, usize) {
        match *self {
            BView::Panels(b) => (b.column(j), PANEL),
            BView::Rows { words, stride } => (words[j..].as_ptr(), stride),
        }
    }
}

/// The tiled product behind [`gemm`] and [`gemm_shifted`].
#[allow(clippy::too_many_arguments)]
fn product(
    m: usize,
    a: &[i16],
    pairs: usize,
    offs: &[usize],
    b: BView,
    n: usize,
    c: &mut [i32],
    parallel: bool,
    finish: Option<Finish>,
) {
    let depth = pairs * offs.len();
    let k2 = 2 * depth;
    assert!(c.len() >= m * n, "C holds {} of {}", c.len(), m * n);
    let rows = m.div_ceil(ROW_ALIGN) * ROW_ALIGN;
    assert!(a.len() >= rows * k2, "A holds {} of {rows} × {k2}", a.len());
    if m == 0 || n == 0 {
        return;
    }
    if depth == 0 {
        c[..m * n].fill(0);
        if let Some(f) = finish {
            for (i, row) in c[..m * n].chunks_mut(n).enumerate() {
                f(i, row);
            }
        }
        return;
    }
    let kern = kernel(isa::active(), vnni());
    let (mr, nr) = (kern.mr, kern.nr);
    // Columns per task: a block of B small enough to stay in L2 while every row panel of
    // A passes over it.
    let nc = ((256 * 1024) / (4 * depth)).clamp(nr, 512) / nr * nr;
    let par = parallel && m * n * k2 >= 1 << 20 && rayon::current_num_threads() > 1;
    let nc = if par {
        nc.min(
            (n / (4 * rayon::current_num_threads()))
                .max(nr)
                .div_ceil(nr)
                * nr,
        )
    } else {
        nc
    };
    let blocks = n.div_ceil(nc);
    let cp = Shared(c.as_mut_ptr());
    let task = |t: usize| {
        let (c0, cols) = (t * nc, (n - t * nc).min(nc));
        let c = cp.get();
        for j0 in (c0..c0 + cols).step_by(nr) {
            let width = (c0 + cols - j0).min(nr);
            let (bp, ldb) = b.at(j0);
            for i0 in (0..m).step_by(mr) {
                let height = (m - i0).min(mr);
                let a = a[i0 * k2..].as_ptr().cast::<i32>();
                if height == mr && width == nr {
                    // SAFETY: a full tile: rows i0.. of A (padded to ROW_ALIGN), the tile's
                    // columns of every pair row (inside one panel: nr divides PANEL; or
                    // inside the stride, which reaches every shifted column), and tile
                    // (i0, j0) of C, which no other task writes.
                    unsafe { (kern.tile)(pairs, offs, a, depth, bp, ldb, c.add(i0 * n + j0), n) };
                } else {
                    let mut buf = [0i32; 8 * 32];
                    // SAFETY: as above, into a tile-sized buffer (rows past `m` are A's
                    // zero padding, columns past `n` B's).
                    unsafe { (kern.tile)(pairs, offs, a, depth, bp, ldb, buf.as_mut_ptr(), nr) };
                    for i in 0..height {
                        for j in 0..width {
                            // SAFETY: (i0 + i, j0 + j) lies inside this task's part of C.
                            unsafe { *c.add((i0 + i) * n + j0 + j) = buf[i * nr + j] };
                        }
                    }
                }
            }
        }
        if let Some(f) = finish {
            for i in 0..m {
                // SAFETY: columns c0.. of row i lie inside C and belong to this task alone.
                f(i, unsafe {
                    std::slice::from_raw_parts_mut(c.add(i * n + c0), cols)
                });
            }
        }
    };
    if par {
        (0..blocks).into_par_iter().for_each(task);
    } else {
        (0..blocks).for_each(task);
    }
}

/// Dot products of int16 rows: `c[r·n + o] = Σ_k x[r][k] · w[o][k]` for `rows` rows of `x`
/// (row stride `k`) and `n` rows of `w` (row stride `ldw ≥ k`), the matrix-vector form of
/// the fully connected layers (one image is one row). The caller guarantees [`fits`].
pub(crate) fn dots(
    x: &[i16],
    rows: usize,
    k: usize,
    w: &[i16],
    ldw: usize,
    n: usize,
    c: &mut [i32],
) {
    assert!(x.len() >= rows * k && c.len() >= rows * n && (n == 0 || w.len() >= (n - 1) * ldw + k));
    let run = |(r, out): (usize, &mut [i32])| {
        let xr = &x[r * k..][..k];
        for (o, v) in out.iter_mut().enumerate() {
            *v = dot(xr, &w[o * ldw..][..k]);
        }
    };
    if rows * n * k >= 1 << 20 && rayon::current_num_threads() > 1 {
        c[..rows * n].par_chunks_mut(n).enumerate().for_each(run);
    } else {
        c[..rows * n].chunks_mut(n).enumerate().for_each(run);
    }
}

isa::by_level!(
    /// `Σ a[i]·b[i]` in int32 (LLVM turns the widening products into `pmaddwd`).
    fn dot(a: &[i16], b: &[i16]) -> i32 => dot_body
);

#[inline(always)]
fn dot_body(a: &[i16], b: &[i16]) -> i32 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| x as i32 * y as i32)
        .fold(0i32, i32::wrapping_add)
}

/// Raw pointers handed to worker threads; tasks write disjoint elements.
#[derive(Clone, Copy)]
struct Shared(*mut i32);
// SAFETY: used only for C and for the words of `PairRows`, which outlive the parallel
// section and whose elements each task writes alone.
unsafe impl Send for Shared {}
// SAFETY: as above.
unsafe impl Sync for Shared {}

impl Shared {
    /// The pointer (a method, so that closures capture the whole `Shared`).
    fn get(&self) -> *mut i32 {
        self.0
    }
}

/// One compiled tile: `MR × NR` outputs summed over taps `t` and pairs `p`, `A` word rows
/// at `a + i·lda` (word `t·pairs + p`), `B` pair rows at `b + offs[t] + p·ldb`, written to
/// `c + i·ldc + j`.
type TileFn = unsafe fn(usize, &[usize], *const i32, usize, *const i32, usize, *mut i32, usize);

#[derive(Clone, Copy)]
struct Kernel {
    mr: usize,
    nr: usize,
    tile: TileFn,
}

/// Whether the CPU has the fused 16-bit dot-product instructions (AVX-512 VNNI, or
/// AVX-VNNI for 256-bit vectors). They change the speed, never a result.
fn vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<(bool, bool)> = std::sync::OnceLock::new();
        let (v512, v256) = *HAS.get_or_init(|| {
            (
                std::arch::is_x86_feature_detected!("avx512vnni"),
                std::arch::is_x86_feature_detected!("avxvnni"),
            )
        });
        match isa::active() {
            Isa::Avx512 => v512,
            Isa::Avx2 => v256,
            Isa::Portable => false,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The tile for a level (with or without VNNI where the level has vectors).
fn kernel(level: Isa, vnni: bool) -> Kernel {
    let (mr, nr, tile): (usize, usize, TileFn) = match (level, vnni) {
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx512, true) => (8, 32, x86::tile512_vnni),
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx512, false) => (8, 32, x86::tile512),
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx2, true) => (4, 16, x86::tile256_vnni),
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx2, false) => (4, 16, x86::tile256),
        _ => (4, 8, tile_portable),
    };
    Kernel { mr, nr, tile }
}

/// The baseline tile: 4 × 8, plain integer arithmetic.
///
/// # Safety
/// `a` must address 4 word rows of `offs.len() · pairs` words at stride `lda`, `b + offs[t]`
/// `pairs` rows of 8 words at stride `ldb` for every tap, and `c` a 4 × 8 tile at stride
/// `ldc`.
#[allow(clippy::too_many_arguments)]
unsafe fn tile_portable(
    pairs: usize,
    offs: &[usize],
    a: *const i32,
    lda: usize,
    b: *const i32,
    ldb: usize,
    c: *mut i32,
    ldc: usize,
) {
    const MR: usize = 4;
    const NR: usize = 8;
    let mut acc = [[0i32; NR]; MR];
    for (t, &off) in offs.iter().enumerate() {
        for p in 0..pairs {
            // SAFETY: row p of the tap's B columns has NR words.
            let bw = unsafe { *(b.add(off + p * ldb) as *const [i32; NR]) };
            let (bl, bh) = (bw.map(|w| w as i16 as i32), bw.map(|w| w >> 16));
            for (i, row) in acc.iter_mut().enumerate() {
                // SAFETY: word t·pairs + p of row i of A.
                let aw = unsafe { *a.add(i * lda + t * pairs + p) };
                let (al, ah) = (aw as i16 as i32, aw >> 16);
                for j in 0..NR {
                    row[j] = row[j].wrapping_add(al * bl[j] + ah * bh[j]);
                }
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        // SAFETY: row i of the tile in C.
        unsafe { *(c.add(i * ldc) as *mut [i32; NR]) = *row };
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// Stamps out an `MR × (2 vectors)` tile: two vectors of `B` words per pair row, one
    /// broadcast word of `A` per row, `$madd(acc, a, b)` adding the lane's two products.
    macro_rules! tile {
        ($(#[$m:meta])* $name:ident, $feat:literal, $mr:literal, $v:ty, $lanes:literal,
         $zero:ident, $load:ident, $store:ident, $set1:ident, |$acc:ident, $x:ident, $y:ident| $madd:expr) => {
            $(#[$m])*
            /// # Safety
            /// The CPU must have the named features; `a` must address the tile's word rows
            /// of `offs.len() · pairs` words at stride `lda`, `b + offs[t]` `pairs` rows of
            /// two vectors at stride `ldb` for every tap, and `c` the tile at stride `ldc`.
            #[target_feature(enable = $feat)]
            #[allow(clippy::too_many_arguments)]
            pub(super) unsafe fn $name(
                pairs: usize,
                offs: &[usize],
                a: *const i32,
                lda: usize,
                b: *const i32,
                ldb: usize,
                c: *mut i32,
                ldc: usize,
            ) {
                let mut acc: [[$v; 2]; $mr] = [[$zero(); 2]; $mr];
                for (t, &off) in offs.iter().enumerate() {
                    // SAFETY: the tap's columns and words (the caller's promise).
                    let (bt, at) = unsafe { (b.add(off), a.add(t * pairs)) };
                    for p in 0..pairs {
                        // SAFETY: row p of the tap's B columns holds two vectors.
                        let (b0, b1) = unsafe {
                            let r = bt.add(p * ldb);
                            ($load(r.cast()), $load(r.add($lanes).cast()))
                        };
                        for i in 0..$mr {
                            // SAFETY: word t·pairs + p of row i of A.
                            let $x = $set1(unsafe { *at.add(i * lda + p) });
                            let [a0, a1] = acc[i];
                            acc[i] = [
                                { let ($acc, $y) = (a0, b0); $madd },
                                { let ($acc, $y) = (a1, b1); $madd },
                            ];
                        }
                    }
                }
                for (i, [v0, v1]) in acc.into_iter().enumerate() {
                    // SAFETY: row i of the tile in C.
                    unsafe {
                        let r = c.add(i * ldc);
                        $store(r.cast(), v0);
                        $store(r.add($lanes).cast(), v1);
                    }
                }
            }
        };
    }

    tile!(
        tile256,
        "avx2",
        4,
        __m256i,
        8,
        _mm256_setzero_si256,
        _mm256_loadu_si256,
        _mm256_storeu_si256,
        _mm256_set1_epi32,
        |acc, x, y| _mm256_add_epi32(acc, _mm256_madd_epi16(x, y))
    );
    tile!(
        tile256_vnni,
        "avx2,avxvnni",
        4,
        __m256i,
        8,
        _mm256_setzero_si256,
        _mm256_loadu_si256,
        _mm256_storeu_si256,
        _mm256_set1_epi32,
        |acc, x, y| _mm256_dpwssd_avx_epi32(acc, x, y)
    );
    tile!(
        tile512,
        "avx512f,avx512bw",
        8,
        __m512i,
        16,
        _mm512_setzero_si512,
        _mm512_loadu_si512,
        _mm512_storeu_si512,
        _mm512_set1_epi32,
        |acc, x, y| _mm512_add_epi32(acc, _mm512_madd_epi16(x, y))
    );
    tile!(
        tile512_vnni,
        "avx512f,avx512bw,avx512vnni",
        8,
        __m512i,
        16,
        _mm512_setzero_si512,
        _mm512_loadu_si512,
        _mm512_storeu_si512,
        _mm512_set1_epi32,
        |acc, x, y| _mm512_dpwssd_epi32(acc, x, y)
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> u64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *seed >> 33
    }

    /// Every kernel this CPU runs (each level, with and without VNNI) against plain i64
    /// sums, on shapes with every kind of edge tile, operands at the 8-bit extremes.
    #[test]
    fn every_kernel_gives_the_exact_sums() {
        let mut seed = 7u64;
        for &(m, k, n) in &[
            (1usize, 1usize, 1usize),
            (3, 5, 7),
            (8, 2, 32),
            (9, 17, 33),
            (16, 9, 100),
            (24, 64, 65),
            (5, 300, 19),
            (40, 27, 600),
        ] {
            let rows = m.div_ceil(ROW_ALIGN) * ROW_ALIGN;
            let k2 = k.div_ceil(2) * 2;
            let mut a = vec![0i16; rows * k2];
            let mut wi = vec![vec![0i64; k]; m];
            for i in 0..m {
                for p in 0..k {
                    let v = match lcg(&mut seed) % 5 {
                        0 => -128,
                        1 => 127,
                        _ => (lcg(&mut seed) % 256) as i64 - 128,
                    };
                    a[i * k2 + p] = v as i16;
                    wi[i][p] = v;
                }
            }
            let xb: Vec<Vec<i64>> = (0..k)
                .map(|_| {
                    (0..n)
                        .map(|_| (lcg(&mut seed) % 511) as i64 - 255)
                        .collect()
                })
                .collect();
            let b = PairRows::build(k, n, true, |p, dst| {
                for (j, d) in dst.iter_mut().enumerate() {
                    let hi = xb.get(2 * p + 1).map_or(0, |r| r[j] as i16);
                    *d = pair(xb[2 * p][j] as i16, hi);
                }
            });
            let want: Vec<i32> = (0..m * n)
                .map(|e| (0..k).map(|p| wi[e / n][p] * xb[p][e % n]).sum::<i64>() as i32)
                .collect();
            for level in isa::available() {
                for v in [false, true] {
                    if v && !isa::with_cap(level, vnni) {
                        continue;
                    }
                    let kern = kernel(level, v);
                    // Run that kernel directly (the driver picks by the active level).
                    let mut c = vec![i32::MIN; m * n];
                    isa::with_cap(level, || {
                        for j0 in (0..n).step_by(kern.nr) {
                            for i0 in (0..m).step_by(kern.mr) {
                                let mut buf = [0i32; 8 * 32];
                                // SAFETY: padded operands, a tile-sized buffer; this CPU
                                // has the level's features.
                                unsafe {
                                    (kern.tile)(
                                        b.pairs,
                                        &[0],
                                        a[i0 * k2..].as_ptr().cast(),
                                        b.pairs,
                                        b.column(j0),
                                        PANEL,
                                        buf.as_mut_ptr(),
                                        kern.nr,
                                    )
                                };
                                for i in 0..kern.mr.min(m - i0) {
                                    for j in 0..kern.nr.min(n - j0) {
                                        c[(i0 + i) * n + j0 + j] = buf[i * kern.nr + j];
                                    }
                                }
                            }
                        }
                    });
                    assert_eq!(c, want, "{level} vnni={v}: {m}×{k}×{n}");
                }
                let mut c = vec![i32::MIN; m * n];
                isa::with_cap(level, || gemm(m, &a, &b, &mut c, true, None));
                assert_eq!(c, want, "{level} driver: {m}×{k}×{n}");
                // the finishing pass sees every sum once, with its row
                let f = |i: usize, run: &mut [i32]| {
                    for v in run {
                        *v = v.wrapping_add(7 * i as i32);
                    }
                };
                isa::with_cap(level, || gemm(m, &a, &b, &mut c, true, Some(&f)));
                for (e, (&got, &w)) in c.iter().zip(&want).enumerate() {
                    assert_eq!(got, w + 7 * (e / n) as i32, "{level} finish");
                }
                let xt: Vec<i16> = (0..n)
                    .flat_map(|j| (0..k).map(|p| xb[p][j] as i16).collect::<Vec<_>>())
                    .collect();
                let mut d = vec![0i32; n * m];
                isa::with_cap(level, || dots(&xt, n, k, &a, k2, m, &mut d));
                for e in 0..m * n {
                    assert_eq!(d[(e % n) * m + e / n], want[e], "{level} dots");
                }
            }
        }
    }

    #[test]
    fn the_bound_admits_exactly_the_sums_that_fit() {
        assert!(fits(4608, 128, 255));
        assert!(fits(65_000, 128, 255));
        assert!(!fits(70_000, 128, 255));
        assert!(!fits(1, 32_768, 1));
        assert!(fits(1, 32_767, 32_767));
    }
}

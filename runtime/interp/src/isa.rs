//! The instruction-set level the interpreter's kernels run at, and the switch that caps it.
//!
//! Kernels with a vector form are compiled three times from one source — for AVX-512, for
//! AVX2 and for the portable baseline — and pick a copy at run time by [`active`]. Every
//! copy performs the same sequence of IEEE operations on every output element (vectors run
//! across output elements, never along a reduction, and no multiply is fused into an add),
//! so the level changes only the speed, never a bit of the result. The level exists as a
//! switch so that tests can prove exactly that on whatever machine they run.
//!
//! `TRELLIS_ISA=avx512|avx2|portable` caps the level (a cap above what the CPU offers
//! leaves the CPU's best); unset, the kernels use the best the CPU has.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicU8, Ordering};

/// The environment variable that caps the instruction set.
pub const ENV: &str = "TRELLIS_ISA";

/// An instruction-set level, from the baseline up.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// The target's baseline (SSE2 on x86-64, NEON on AArch64): what any CPU of the
    /// architecture runs.
    Portable,
    /// x86-64 with AVX2 and FMA (x86-64-v3). The kernels use 256-bit vectors.
    Avx2,
    /// x86-64 with AVX-512 F/BW/CD/DQ/VL (x86-64-v4). The kernels use 512-bit vectors.
    Avx512,
}

/// A `TRELLIS_ISA` value that names no level.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{ENV}={0:?} is not an instruction-set level: use avx512, avx2 or portable")]
pub struct UnknownIsa(pub String);

impl Isa {
    /// Every level, lowest first.
    pub const ALL: [Isa; 3] = [Isa::Portable, Isa::Avx2, Isa::Avx512];

    /// The name `TRELLIS_ISA` takes.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Parses a level name (as `TRELLIS_ISA` takes it).
    pub fn parse(s: &str) -> Result<Isa, UnknownIsa> {
        Isa::ALL
            .into_iter()
            .find(|i| i.name() == s.trim().to_ascii_lowercase())
            .ok_or_else(|| UnknownIsa(s.to_string()))
    }

    fn code(self) -> u8 {
        self as u8 + 1
    }

    fn from_code(c: u8) -> Option<Isa> {
        Isa::ALL.get(usize::from(c).checked_sub(1)?).copied()
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The best level this CPU offers (detected once).
pub fn detected() -> Isa {
    static BEST: OnceLock<Isa> = OnceLock::new();
    *BEST.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Isa {
    use std::arch::is_x86_feature_detected as has;
    let v3 = has!("avx2") && has!("fma");
    let v4 = v3
        && has!("avx512f")
        && has!("avx512bw")
        && has!("avx512cd")
        && has!("avx512dq")
        && has!("avx512vl");
    if v4 {
        Isa::Avx512
    } else if v3 {
        Isa::Avx2
    } else {
        Isa::Portable
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Isa {
    Isa::Portable
}

/// The levels this CPU can run, lowest first.
pub fn available() -> Vec<Isa> {
    Isa::ALL.into_iter().filter(|&i| i <= detected()).collect()
}

/// The cap in `TRELLIS_ISA`: `None` when unset or empty.
pub fn env_cap() -> Result<Option<Isa>, UnknownIsa> {
    match std::env::var(ENV) {
        Ok(s) if !s.trim().is_empty() => Isa::parse(&s).map(Some),
        _ => Ok(None),
    }
}

/// 0: not yet read from the environment; 255: no cap; otherwise `Isa::code`.
static CAP: AtomicU8 = AtomicU8::new(0);
const NO_CAP: u8 = u8::MAX;

/// The level the kernels use now: the CPU's best, capped by [`set_cap`] or, failing that,
/// by `TRELLIS_ISA`. An unparsable `TRELLIS_ISA` caps at the portable level (the command
/// line reports it as an error before any kernel runs; see [`env_cap`]).
pub fn active() -> Isa {
    let mut c = CAP.load(Ordering::Relaxed);
    if c == 0 {
        c = match env_cap() {
            Ok(Some(i)) => i.code(),
            Ok(None) => NO_CAP,
            Err(_) => Isa::Portable.code(),
        };
        // A concurrent set_cap wins over the environment.
        c = match CAP.compare_exchange(0, c, Ordering::Relaxed, Ordering::Relaxed) {
            Ok(_) => c,
            Err(now) => now,
        };
    }
    match Isa::from_code(c) {
        Some(cap) => cap.min(detected()),
        None => detected(),
    }
}

/// Caps the level for the whole process (`None` lifts the cap, the environment included).
/// Meant for tests and benchmarks that compare levels; results never depend on it.
pub fn set_cap(cap: Option<Isa>) {
    CAP.store(cap.map_or(NO_CAP, Isa::code), Ordering::Relaxed);
}

/// Runs `f` with the level capped at `cap`, then restores the previous cap. Calls from
/// different threads take turns, so one caller's level never changes under another's.
pub fn with_cap<R>(cap: Isa, f: impl FnOnce() -> R) -> R {
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let _ = active(); // settle the environment's cap first
    let before = CAP.load(Ordering::Relaxed);
    CAP.store(cap.code(), Ordering::Relaxed);
    struct Restore(u8);
    impl Drop for Restore {
        fn drop(&mut self) {
            CAP.store(self.0, Ordering::Relaxed);
        }
    }
    let _restore = Restore(before);
    f()
}

/// Defines `fn $name(args) -> R`, which runs `$body(args)` — an `#[inline(always)]`
/// function — compiled for the active level: one copy per level, each built for that
/// level's instruction set, so the plain loops in `$body` are vectorised for it. For
/// integer kernels, whose results cannot depend on the level; float kernels go through
/// [`crate::mac`]'s per-level copies, which also fix the multiply-accumulate.
macro_rules! by_level {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? => $body:path) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512cd,avx512dq,avx512vl,avx2,fma")]
                fn v4($($a: $t),*) $(-> $r)? {
                    $body($($a),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn v3($($a: $t),*) $(-> $r)? {
                    $body($($a),*)
                }
                match $crate::isa::active() {
                    // SAFETY: `active` never exceeds the level the CPU was detected to run.
                    $crate::isa::Isa::Avx512 => return unsafe { v4($($a),*) },
                    // SAFETY: as above.
                    $crate::isa::Isa::Avx2 => return unsafe { v3($($a),*) },
                    $crate::isa::Isa::Portable => {}
                }
            }
            $body($($a),*)
        }
    };
}
pub(crate) use by_level;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_refused() {
        for i in Isa::ALL {
            assert_eq!(Isa::parse(i.name()), Ok(i));
        }
        assert_eq!(Isa::parse(" AVX2 "), Ok(Isa::Avx2));
        assert!(Isa::parse("sse4").is_err());
        assert!(available().contains(&Isa::Portable));
        assert_eq!(available().last(), Some(&detected()));
    }

    #[test]
    fn a_cap_never_exceeds_the_cpu() {
        for i in Isa::ALL {
            let got = with_cap(i, active);
            assert_eq!(got, i.min(detected()));
        }
    }
}

//! Runtime instruction-set selection for the tile kernels. The kernels are written once as plain
//! Rust with fixed-width, branch-free lane loops; [`multiversion`] compiles them again with AVX2
//! and with AVX-512 enabled and calls the best copy the CPU supports. Every copy does the same IEEE
//! operations in the same order (Rust never contracts `a * b + c` into an FMA), so they give
//! bit-identical results: the choice changes speed only. `NEMOSPLAT_SIMD=portable|avx2|avx512`
//! caps the level (for benchmarks and tests).

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// 0: no override; 1 + level otherwise.
static FORCED: AtomicU8 = AtomicU8::new(0);

/// Instruction-set level of the tile kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Portable,
    Avx2,
    Avx512,
}

impl Level {
    /// The level named by a `multiversion!` cap.
    #[inline(always)]
    pub const fn cap(name: &str) -> Level {
        match name.as_bytes() {
            b"avx2" => Level::Avx2,
            b"portable" => Level::Portable,
            _ => Level::Avx512,
        }
    }
}

fn detect() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        let avx512 = std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512bw");
        if avx512 && std::is_x86_feature_detected!("avx2") {
            return Level::Avx512;
        }
        if std::is_x86_feature_detected!("avx2") {
            return Level::Avx2;
        }
    }
    Level::Portable
}

/// Caps the level for the whole process (`None` restores detection). Since every level gives the
/// same bits this only changes speed; tests use it to prove exactly that.
pub fn force_level(level: Option<Level>) {
    FORCED.store(level.map_or(0, |l| l as u8 + 1), Ordering::Relaxed);
}

/// The level in use: the best the CPU supports, capped by `NEMOSPLAT_SIMD` or [`force_level`].
#[inline]
pub fn level() -> Level {
    let detected = detected();
    match FORCED.load(Ordering::Relaxed) {
        1 => Level::Portable,
        2 => Level::Avx2.min(detected),
        3 => Level::Avx512.min(detected),
        _ => detected,
    }
}

fn detected() -> Level {
    static LEVEL: OnceLock<Level> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        let cap = match std::env::var("NEMOSPLAT_SIMD").as_deref() {
            Ok("portable") => Level::Portable,
            Ok("avx2") => Level::Avx2,
            _ => Level::Avx512,
        };
        detect().min(cap)
    })
}

/// Defines `$name`, a function with the signature given, that runs `$body` compiled for the best
/// instruction set the CPU has, up to the cap given first (`avx512` or `avx2`; the backward tile
/// kernel is capped at AVX2, which measured 1.5x faster than its AVX-512 copy here). `$body` must
/// only call `#[inline(always)]` code so that it is really compiled once per level.
macro_rules! multiversion {
    (
        $cap:ident,
        $(#[$meta:meta])*
        fn $name:ident<$T:ident: Real>($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty $body:block
    ) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        fn $name<$T: Real>($($arg: $ty),*) -> $ret {
            #[inline(always)]
            fn portable<$T: Real>($($arg: $ty),*) -> $ret $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            #[allow(unsafe_code)]
            unsafe fn avx2<$T: Real>($($arg: $ty),*) -> $ret {
                portable($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,avx512f,avx512vl,avx512dq,avx512bw")]
            #[allow(unsafe_code, dead_code)]
            unsafe fn avx512<$T: Real>($($arg: $ty),*) -> $ret {
                portable($($arg),*)
            }
            match $crate::simd::level().min($crate::simd::Level::cap(stringify!($cap))) {
                // SAFETY: each copy runs only where `level` detected its CPU features.
                #[cfg(target_arch = "x86_64")]
                #[allow(unsafe_code)]
                $crate::simd::Level::Avx512 => unsafe { avx512($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                #[allow(unsafe_code)]
                $crate::simd::Level::Avx2 => unsafe { avx2($($arg),*) },
                _ => portable($($arg),*),
            }
        }
    };
}
pub(crate) use multiversion;

/// The CPU's model name (`/proc/cpuinfo`'s first `model name`; "unknown CPU" elsewhere), for
/// benchmark tables: timings mean nothing without the machine.
pub fn cpu_model() -> String {
    let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
        return "unknown CPU".into();
    };
    // Virtual machines often name only the vendor line ("AMD EPYC"): the family and model
    // numbers tell Zen 3 (25 / 1) from Zen 4 (25 / 17), whose AVX-512 differ.
    let field = |key: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let name = field("model name").unwrap_or_else(|| "unknown CPU".into());
    match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => format!("{name} (family {f} model {m})"),
        _ => name,
    }
}

/// One line naming the machine for a benchmark table: CPU, SIMD level the kernels run, cores.
pub fn machine_line() -> String {
    format!(
        "machine: {}, kernels at {:?} (best available {:?}), {} rayon threads",
        cpu_model(),
        level(),
        detect(),
        rayon::current_num_threads()
    )
}

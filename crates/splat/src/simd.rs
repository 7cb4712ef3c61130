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

/// Total and steal jiffies of `/proc/stat`'s aggregate `cpu` line (`user nice system idle
/// iowait irq softirq steal ...`; guest time is already inside user), `None` when it is not
/// such a line.
fn parse_cpu_line(line: &str) -> Option<(u64, u64)> {
    let mut it = line.split_whitespace();
    if it.next()? != "cpu" {
        return None;
    }
    let v: Vec<u64> = it.take(8).map(str::parse).collect::<Result<_, _>>().ok()?;
    (v.len() == 8).then(|| (v.iter().sum(), v[7]))
}

fn read_cpu_line() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    parse_cpu_line(stat.lines().next()?)
}

/// The hypervisor's steal over a stretch of time: the share of the machine's CPU time that its
/// virtual CPUs were ready but another guest ran (`/proc/stat`). On a shared VM a timing means
/// little without it: the 2-vCPU Zen 4 of `docs/BENCHMARKS.md` measured 0-47 %, and every
/// wall time moved with it.
#[derive(Clone, Copy, Debug)]
pub struct StealMeter {
    start: Option<(u64, u64)>,
}

impl StealMeter {
    /// Starts measuring now.
    pub fn start() -> Self {
        StealMeter {
            start: read_cpu_line(),
        }
    }

    /// Steal share in `[0, 1]` since [`Self::start`]; `None` where `/proc/stat` is missing or
    /// no time has passed.
    pub fn share(&self) -> Option<f64> {
        let (t0, s0) = self.start?;
        let (t1, s1) = read_cpu_line()?;
        let dt = t1.checked_sub(t0).filter(|&d| d > 0)?;
        Some(s1.saturating_sub(s0) as f64 / dt as f64)
    }

    /// "CPU steal N %", for a command's last line.
    pub fn short(&self) -> String {
        self.share().map_or("CPU steal not measured".into(), |v| {
            format!("CPU steal {:.0} %", 100.0 * v)
        })
    }

    /// A line for the end of a benchmark table.
    pub fn line(&self) -> String {
        match self.share() {
            Some(s) => format!(
                "CPU steal during the run: {:.0} % of the machine's time (another guest ran; the timings above are inflated by about 1 / (1 - steal) where the work was CPU-bound)",
                100.0 * s
            ),
            None => "CPU steal during the run: not measured (no /proc/stat)".into(),
        }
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

#[cfg(test)]
mod steal_tests {
    use super::parse_cpu_line;

    #[test]
    fn the_aggregate_cpu_line_gives_total_and_steal() {
        let line = "cpu  2619810 74240 289468 1311840 12684 0 4933 194346 0 0";
        assert_eq!(
            parse_cpu_line(line),
            Some((
                2_619_810 + 74_240 + 289_468 + 1_311_840 + 12_684 + 4_933 + 194_346,
                194_346
            )),
            "total and steal of a /proc/stat line"
        );
        assert_eq!(
            parse_cpu_line("cpu0 1 2 3 4 5 6 7 8"),
            None,
            "a per-CPU line"
        );
        assert_eq!(
            parse_cpu_line("cpu 1 2 3"),
            None,
            "an old kernel's short line"
        );
        assert_eq!(parse_cpu_line("cpu 1 2 x 4 5 6 7 8"), None, "not a number");
    }
}

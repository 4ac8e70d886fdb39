//! Which instruction set the SIMD kernels run on: the widest the CPU has, or a narrower one
//! asked for with `MNAV_SIMD=scalar|avx2|avx512`, so every path can be benchmarked and tested on
//! any machine. The kernels (costmap min-plus, descriptor matching, MASt3R's reciprocal search)
//! are written once over `pulp`'s safe SIMD abstraction and run through [`SimdPath::dispatch`].
//!
//! ```
//! use mnav_core::simd::SimdPath;
//!
//! let path = SimdPath::current();
//! assert!(SimdPath::available().contains(&path));
//! assert_eq!("avx2".parse::<SimdPath>(), Ok(SimdPath::Avx2));
//! ```
//!
//! candle's matrix products (gemm) pick their own instruction set and read no variable.

use std::str::FromStr;
use std::sync::OnceLock;

use pulp::{Simd, WithSimd};

/// `0, 1, 2, …` as a vector of `simd`'s width (up to AVX-512's sixteen `f32` lanes): lane numbers,
/// for masking the lanes past a slice's end or tracking where a running minimum was found.
#[inline(always)]
pub(crate) fn lane_numbers<S: Simd>(simd: S) -> S::f32s {
    const NUMBERS: [f32; 16] = [
        0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
    ];
    simd.partial_load_f32s(&NUMBERS[..S::F32_LANES])
}

/// The environment variable that caps the instruction set.
pub const SIMD_VARIABLE: &str = "MNAV_SIMD";

/// The instruction sets the kernels are compiled for; which one runs is chosen at run time, so
/// binaries are not tied to the build machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SimdPath {
    /// One lane; any CPU.
    Scalar,
    /// x86-64-v3: AVX2 + FMA (+ POPCNT, BMI), 8 × f32.
    Avx2,
    /// x86-64-v4: AVX-512, 16 × f32.
    Avx512,
}

impl FromStr for SimdPath {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "scalar" => Ok(SimdPath::Scalar),
            "avx2" => Ok(SimdPath::Avx2),
            "avx512" => Ok(SimdPath::Avx512),
            other => Err(format!(
                "{SIMD_VARIABLE}={other:?}: expected scalar, avx2 or avx512"
            )),
        }
    }
}

impl SimdPath {
    pub fn name(self) -> &'static str {
        match self {
            SimdPath::Scalar => "scalar",
            SimdPath::Avx2 => "avx2",
            SimdPath::Avx512 => "avx512",
        }
    }

    /// Every path this CPU can run, narrowest first.
    pub fn available() -> Vec<SimdPath> {
        let mut paths = vec![SimdPath::Scalar];
        #[cfg(target_arch = "x86_64")]
        {
            if pulp::x86::V3::try_new().is_some() {
                paths.push(SimdPath::Avx2);
            }
            if pulp::x86::V4::try_new().is_some() {
                paths.push(SimdPath::Avx512);
            }
        }
        paths
    }

    /// The widest path this CPU can run.
    pub fn best() -> SimdPath {
        Self::available().pop().unwrap_or(SimdPath::Scalar)
    }

    /// What `MNAV_SIMD` asks for: `Ok(None)` when unset or empty, an error naming the value when it
    /// is not a path.
    pub fn requested() -> Result<Option<SimdPath>, String> {
        match std::env::var(SIMD_VARIABLE) {
            Ok(v) if !v.trim().is_empty() => v.parse().map(Some),
            _ => Ok(None),
        }
    }

    /// The path the kernels run on: the widest available, capped by `MNAV_SIMD` (a path the CPU
    /// lacks gives the widest it has; a value that is not a path is ignored here, and refused by
    /// the binaries at start, [`SimdPath::requested`]). Read once per process.
    pub fn current() -> SimdPath {
        static CURRENT: OnceLock<SimdPath> = OnceLock::new();
        *CURRENT.get_or_init(|| {
            let best = Self::best();
            match Self::requested() {
                Ok(Some(cap)) => cap.min(best),
                _ => best,
            }
        })
    }

    /// Runs `op` with this path's instruction set (scalar where the CPU lacks it).
    pub fn dispatch<Op: WithSimd>(self, op: Op) -> Op::Output {
        #[cfg(target_arch = "x86_64")]
        match self {
            SimdPath::Avx512 => {
                if let Some(simd) = pulp::x86::V4::try_new() {
                    return Simd::vectorize(simd, op);
                }
            }
            SimdPath::Avx2 => {
                if let Some(simd) = pulp::x86::V3::try_new() {
                    return Simd::vectorize(simd, op);
                }
            }
            SimdPath::Scalar => {}
        }
        Simd::vectorize(pulp::Scalar::new(), op)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_back_and_bad_values_are_named() {
        for path in [SimdPath::Scalar, SimdPath::Avx2, SimdPath::Avx512] {
            assert_eq!(path.name().parse::<SimdPath>(), Ok(path));
        }
        assert_eq!(" AVX2 ".parse::<SimdPath>(), Ok(SimdPath::Avx2));
        let err = "sse9".parse::<SimdPath>().unwrap_err();
        assert!(err.contains("MNAV_SIMD") && err.contains("sse9"), "{err}");
        assert!(SimdPath::Scalar < SimdPath::Avx2 && SimdPath::Avx2 < SimdPath::Avx512);
        assert_eq!(SimdPath::available()[0], SimdPath::Scalar);
        assert!(SimdPath::current() <= SimdPath::best());
    }
}

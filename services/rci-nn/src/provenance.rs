//! What made a number: the commit and build profile of the binary, and the machine it ran on
//! (CPU model and ISA level, libtorch, threads, device). `rci doctor` prints this record and
//! every `rci run` report carries it, because libtorch's CPU kernels round differently by
//! instruction set, so the same seed gives different runs on an AVX2 and an AVX-512 CPU.

use serde::{Deserialize, Serialize};

/// What the binary knows of itself; each binary fills it from its own build script, so a
/// new commit rebuilds that binary only, not this library and everything above it.
#[derive(Debug, Clone, Copy)]
pub struct Build {
    /// `git rev-parse --short=12 HEAD` at build time, `+dirty` when tracked files differed;
    /// `unknown` outside a checkout.
    pub commit: &'static str,
    /// `dev` or `release` (cargo's profile family: `bench` builds are `release`).
    pub profile: &'static str,
}

/// One number's origin.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    pub commit: String,
    pub profile: String,
    /// `/proc/cpuinfo`'s model name, with family/model/stepping (VMs often hide the name).
    pub cpu_model: String,
    /// The highest of `amx-bf16`, `avx512-bf16`, `avx512`, `avx2`, `baseline`: what decides
    /// which kernels libtorch's CPU dispatch picks.
    pub isa: String,
    /// Logical CPUs the process may use.
    pub cpus: usize,
    /// The loaded libtorch's version (`torch/version.py` beside it), `unknown` if not found.
    pub libtorch: String,
    pub torch_threads: i32,
    pub device: String,
}

impl Provenance {
    /// This process's record.
    pub fn collect(build: Build) -> Self {
        let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        Self {
            commit: build.commit.to_string(),
            profile: build.profile.to_string(),
            cpu_model: cpu_model(&cpu),
            isa: isa_level(&cpu).to_string(),
            cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
            libtorch: libtorch_version(),
            torch_threads: tch::get_num_threads(),
            device: format!("{:?}", crate::default_device()),
        }
    }

    /// One line for the top of a report.
    pub fn line(&self) -> String {
        format!(
            "commit {} ({} build) · {} · ISA {} · {} CPUs, {} torch threads · libtorch {} · {}",
            self.commit,
            self.profile,
            self.cpu_model,
            self.isa,
            self.cpus,
            self.torch_threads,
            self.libtorch,
            self.device
        )
    }
}

fn field<'a>(cpuinfo: &'a str, name: &str) -> Option<&'a str> {
    cpuinfo
        .lines()
        .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim())
}

fn cpu_model(cpuinfo: &str) -> String {
    let name = field(cpuinfo, "model name").unwrap_or("unknown CPU");
    match (
        field(cpuinfo, "cpu family"),
        field(cpuinfo, "model"),
        field(cpuinfo, "stepping"),
    ) {
        (Some(f), Some(m), Some(s)) => format!("{name} (family {f}, model {m}, stepping {s})"),
        _ => name.to_string(),
    }
}

/// The ISA level from `/proc/cpuinfo`'s flags.
fn isa_level(cpuinfo: &str) -> &'static str {
    let flags: Vec<&str> = field(cpuinfo, "flags")
        .map(|f| f.split_whitespace().collect())
        .unwrap_or_default();
    let has = |f: &str| flags.contains(&f);
    if has("amx_bf16") {
        "amx-bf16"
    } else if has("avx512_bf16") {
        "avx512-bf16"
    } else if has("avx512f") {
        "avx512"
    } else if has("avx2") {
        "avx2"
    } else {
        "baseline"
    }
}

/// The version of the libtorch this process mapped: the wheel's `torch/version.py` (or a
/// standalone libtorch's `build-version`) next to the `lib/` that holds `libtorch_cpu.so`.
fn libtorch_version() -> String {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
    let Some(lib) = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .find(|p| p.ends_with("/libtorch_cpu.so"))
    else {
        return "unknown".into();
    };
    let Some(root) = std::path::Path::new(lib).parent().and_then(|d| d.parent()) else {
        return "unknown".into();
    };
    if let Ok(py) = std::fs::read_to_string(root.join("version.py")) {
        let version = py.lines().find_map(|l| {
            let v = l.strip_prefix("__version__")?.split_once('=')?.1.trim();
            Some(v.trim_matches(|c| c == '\'' || c == '"').to_string())
        });
        if let Some(v) = version {
            return v;
        }
    }
    std::fs::read_to_string(root.join("build-version"))
        .map(|v| v.trim().to_string())
        .unwrap_or_else(|_| "unknown".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPYC: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\n\
        model\t\t: 2\nmodel name\t: AMD EPYC\nstepping\t: 1\n\
        flags\t\t: fpu sse2 avx2 avx512f avx512_bf16\n";

    #[test]
    fn cpu_fields_and_isa_level_come_from_cpuinfo() {
        assert_eq!(cpu_model(EPYC), "AMD EPYC (family 26, model 2, stepping 1)");
        assert_eq!(isa_level(EPYC), "avx512-bf16");
        assert_eq!(isa_level(&EPYC.replace(" avx512_bf16", "")), "avx512");
        assert_eq!(isa_level(&EPYC.replace(" avx512f avx512_bf16", "")), "avx2");
        assert_eq!(isa_level("flags : fpu amx_bf16 avx2"), "amx-bf16");
        assert_eq!(isa_level(""), "baseline");
        assert_eq!(cpu_model(""), "unknown CPU");
    }

    #[test]
    fn this_process_finds_its_libtorch() {
        let p = Provenance::collect(Build {
            commit: "abc",
            profile: "dev",
        });
        // the test binary links the pinned wheel (scripts/setup.sh): 2.11.0, maybe +cuXXX
        assert!(p.libtorch.starts_with("2."), "{p:?}");
        assert!(p.line().contains("commit abc (dev build)"), "{}", p.line());
    }
}

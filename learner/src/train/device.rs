//! The device the learner trains on: `--device auto|cpu|cuda|cuda:N` as a
//! closed [`DeviceChoice`], resolved once against the CUDA devices torch
//! sees into a `tch::Device` (or a [`DeviceError`], exit 2), and what this
//! binary knows about CUDA and the CPU for `learner info`.
//!
//! The device is a command-line option, never a config key: the run config
//! and the checkpoints stay device-free, so a run trained on a GPU resumes
//! or evaluates on a CPU and the reverse.

use std::fmt;
use std::str::FromStr;

use tch::Device;

/// The `--device` option.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// The first CUDA device when torch sees one, else the CPU.
    #[default]
    Auto,
    /// The CPU.
    Cpu,
    /// A CUDA device: `cuda` (`None`: the first) or `cuda:N`.
    Cuda(Option<usize>),
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceChoice::Auto => f.write_str("auto"),
            DeviceChoice::Cpu => f.write_str("cpu"),
            DeviceChoice::Cuda(None) => f.write_str("cuda"),
            DeviceChoice::Cuda(Some(n)) => write!(f, "cuda:{n}"),
        }
    }
}

/// A `--device` value that is none of `auto`, `cpu`, `cuda`, `cuda:N`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("expected auto, cpu, cuda or cuda:N (N a device index), got `{value}`")]
pub struct ParseDeviceError {
    /// The value given.
    pub value: String,
}

impl FromStr for DeviceChoice {
    type Err = ParseDeviceError;

    fn from_str(s: &str) -> Result<DeviceChoice, ParseDeviceError> {
        let bad = || ParseDeviceError {
            value: s.to_owned(),
        };
        match s {
            "auto" => Ok(DeviceChoice::Auto),
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" => Ok(DeviceChoice::Cuda(None)),
            _ => {
                let index = s.strip_prefix("cuda:").ok_or_else(bad)?;
                // Digits only: no sign, no spaces, no `+0`.
                if index.is_empty() || !index.bytes().all(|b| b.is_ascii_digit()) {
                    return Err(bad());
                }
                index
                    .parse()
                    .map(|n| DeviceChoice::Cuda(Some(n)))
                    .map_err(|_| bad())
            }
        }
    }
}

/// Why a `--device` cannot be used here.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    /// CUDA was asked for and torch sees no CUDA device.
    #[error(
        "{requested} requested but no CUDA device is visible (torch sees 0){}",
        library_note(*cuda_library_loaded)
    )]
    NoCuda {
        /// The value given (`cuda` or `cuda:N`).
        requested: DeviceChoice,
        /// Whether this process has `libtorch_cuda.so` loaded (`None`:
        /// unknown); without it torch never sees a device.
        cuda_library_loaded: Option<bool>,
    },
    /// `cuda:N` was asked for and torch sees N or fewer devices.
    #[error(
        "cuda:{index} requested but torch sees only {visible} CUDA device(s) (cuda:0 to cuda:{})",
        visible - 1
    )]
    NoSuchCuda {
        /// The index given.
        index: usize,
        /// The devices torch sees (at least 1).
        visible: usize,
    },
}

fn library_note(loaded: Option<bool>) -> &'static str {
    match loaded {
        Some(false) => "; this binary has not loaded libtorch_cuda.so",
        _ => "",
    }
}

impl DeviceChoice {
    /// The device this choice names when torch sees `visible` CUDA devices:
    /// what [`DeviceChoice::resolve`] decides, testable without a GPU.
    pub fn resolve_with(self, visible: usize) -> Result<Device, DeviceError> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Auto if visible == 0 => Ok(Device::Cpu),
            DeviceChoice::Auto => Ok(Device::Cuda(0)),
            DeviceChoice::Cuda(_) if visible == 0 => Err(DeviceError::NoCuda {
                requested: self,
                cuda_library_loaded: cuda_library_loaded(),
            }),
            DeviceChoice::Cuda(None) => Ok(Device::Cuda(0)),
            DeviceChoice::Cuda(Some(index)) if index < visible => Ok(Device::Cuda(index)),
            DeviceChoice::Cuda(Some(index)) => Err(DeviceError::NoSuchCuda { index, visible }),
        }
    }

    /// The device this choice names on this machine (asks torch how many
    /// CUDA devices it sees).
    pub fn resolve(self) -> Result<Device, DeviceError> {
        self.resolve_with(cuda_device_count())
    }
}

/// The CUDA devices torch sees (0 without a GPU, a driver, or
/// `libtorch_cuda.so` loaded).
pub fn cuda_device_count() -> usize {
    usize::try_from(tch::Cuda::device_count()).unwrap_or(0)
}

/// Whether this process has `libtorch_cuda.so` mapped (from
/// `/proc/self/maps`; `None` where that cannot be read). The build links it
/// into the learner when libtorch has it (`build/rpath.rs`).
pub fn cuda_library_loaded() -> Option<bool> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    Some(maps.lines().any(|l| l.ends_with("/libtorch_cuda.so")))
}

/// The instruction-set extensions that decide the update's speed by
/// precision (f32: AVX2 / FMA / AVX-512; bf16: AVX-512 BF16 or AMX), in the
/// order `learner info` lists them, as `/proc/cpuinfo` spells them.
pub const CPU_FLAGS: [&str; 5] = ["avx2", "fma", "avx512f", BF16_FLAGS[0], BF16_FLAGS[1]];

/// The flags of bf16 instructions (AVX-512 BF16, AMX BF16): a CPU with
/// either computes bf16 natively, one with neither emulates it.
pub const BF16_FLAGS: [&str; 2] = ["avx512_bf16", "amx_bf16"];

/// One line on the CPU from `/proc/cpuinfo`'s text: its model name, family
/// and model numbers, logical CPUs, and which of [`CPU_FLAGS`] it has —
/// without bf16 instructions a bf16 update is emulated and much slower than
/// f32 (docs/RESULTS.md, "Does bf16 learn as well as f32?"). `None` when the
/// text names no processor.
pub fn cpu_summary(cpuinfo: &str) -> Option<String> {
    let field = |key: &str| cpu_field(cpuinfo, key);
    let logical = cpuinfo
        .lines()
        .filter(|l| {
            l.split_once(':')
                .is_some_and(|(k, _)| k.trim() == "processor")
        })
        .count();
    if logical == 0 {
        return None;
    }
    let model = field("model name").unwrap_or_else(|| "unknown model".into());
    let flags = field("flags").unwrap_or_default();
    let has: Vec<&str> = flags.split_whitespace().collect();
    let listed: Vec<String> = CPU_FLAGS
        .iter()
        .map(|f| {
            if has.contains(f) {
                (*f).to_owned()
            } else {
                format!("no {f}")
            }
        })
        .collect();
    let numbers = match (field("cpu family"), field("model")) {
        (Some(family), Some(m)) => format!(" (family {family} model {m})"),
        _ => String::new(),
    };
    Some(format!(
        "{model}{numbers}, {logical} logical CPU(s); {}",
        listed.join(", ")
    ))
}

/// The first value of `key` in `/proc/cpuinfo`'s text.
fn cpu_field(cpuinfo: &str, key: &str) -> Option<String> {
    cpuinfo.lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        (k.trim() == key).then(|| v.trim().to_owned())
    })
}

/// Whether the CPU `/proc/cpuinfo`'s text describes has bf16 instructions
/// (AVX-512 BF16 or AMX BF16): what `ppo.bf16 = "auto"` turns bf16 on by.
pub fn cpu_has_bf16(cpuinfo: &str) -> bool {
    cpu_field(cpuinfo, "flags")
        .is_some_and(|flags| flags.split_whitespace().any(|f| BF16_FLAGS.contains(&f)))
}

/// [`cpu_has_bf16`] of this machine (false where `/proc/cpuinfo` cannot be
/// read).
pub fn this_cpu_has_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|text| cpu_has_bf16(&text))
}

/// [`cpu_summary`] of this machine's `/proc/cpuinfo`, or a line saying why
/// there is none: what `learner info` prints and `summary.json` records.
pub fn this_cpu() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| cpu_summary(&text))
        .unwrap_or_else(|| "unknown (no /proc/cpuinfo)".into())
}

/// A device as the logs and `learner info` name it: `cpu`, `cuda:N`.
pub fn device_name(device: Device) -> String {
    match device {
        Device::Cpu => "cpu".to_owned(),
        Device::Cuda(n) => format!("cuda:{n}"),
        Device::Mps => "mps".to_owned(),
        Device::Vulkan => "vulkan".to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_summary_names_the_model_and_which_flags_it_has() {
        let text = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n\
                    model name\t: AMD EPYC 7B13\nflags\t\t: fpu avx2 fma sse\n\n\
                    processor\t: 1\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC 7B13\n";
        assert_eq!(
            cpu_summary(text).unwrap(),
            "AMD EPYC 7B13 (family 25 model 1), 2 logical CPU(s); avx2, fma, no avx512f, \
             no avx512_bf16, no amx_bf16"
        );
        let bf16 = "processor : 0\nmodel name : Xeon\nflags : avx512f avx512_bf16 amx_bf16\n";
        assert_eq!(
            cpu_summary(bf16).unwrap(),
            "Xeon, 1 logical CPU(s); no avx2, no fma, avx512f, avx512_bf16, amx_bf16"
        );
        assert_eq!(cpu_summary("no cpus here"), None);
        assert!(!cpu_has_bf16(text));
        assert!(cpu_has_bf16(bf16));
        assert!(cpu_has_bf16("flags : avx2 amx_bf16\n"));
        assert!(!cpu_has_bf16("flags : avx2 avx512_bf16x\n"));
        assert!(!cpu_has_bf16("no flags line"));
    }

    #[test]
    fn values_parse_and_print_back() {
        for (text, choice) in [
            ("auto", DeviceChoice::Auto),
            ("cpu", DeviceChoice::Cpu),
            ("cuda", DeviceChoice::Cuda(None)),
            ("cuda:0", DeviceChoice::Cuda(Some(0))),
            ("cuda:12", DeviceChoice::Cuda(Some(12))),
        ] {
            assert_eq!(text.parse::<DeviceChoice>(), Ok(choice), "{text}");
            assert_eq!(choice.to_string(), text);
        }
    }

    #[test]
    fn bad_values_are_refused_by_name() {
        for text in [
            "", "gpu", "CPU", "cuda:", "cuda:-1", "cuda:+1", "cuda: 1", "cuda:x", "cuda0", "mps",
            "cuda:1:2",
        ] {
            let e = text.parse::<DeviceChoice>().unwrap_err();
            assert!(e.to_string().contains(&format!("`{text}`")), "{e}");
            assert!(e.to_string().contains("cuda:N"), "{e}");
        }
    }

    #[test]
    fn resolution_without_a_gpu() {
        assert_eq!(DeviceChoice::Auto.resolve_with(0), Ok(Device::Cpu));
        assert_eq!(DeviceChoice::Cpu.resolve_with(0), Ok(Device::Cpu));
        for requested in [DeviceChoice::Cuda(None), DeviceChoice::Cuda(Some(0))] {
            let e = requested.resolve_with(0).unwrap_err();
            assert!(matches!(e, DeviceError::NoCuda { .. }), "{e}");
            let text = e.to_string();
            assert!(
                text.starts_with(&format!(
                    "{requested} requested but no CUDA device is visible (torch sees 0)"
                )),
                "{text}"
            );
        }
    }

    #[test]
    fn resolution_with_gpus() {
        assert_eq!(DeviceChoice::Auto.resolve_with(2), Ok(Device::Cuda(0)));
        assert_eq!(DeviceChoice::Cpu.resolve_with(2), Ok(Device::Cpu));
        assert_eq!(
            DeviceChoice::Cuda(None).resolve_with(2),
            Ok(Device::Cuda(0))
        );
        assert_eq!(
            DeviceChoice::Cuda(Some(1)).resolve_with(2),
            Ok(Device::Cuda(1))
        );
        let e = DeviceChoice::Cuda(Some(3)).resolve_with(2).unwrap_err();
        assert_eq!(
            e,
            DeviceError::NoSuchCuda {
                index: 3,
                visible: 2
            }
        );
        assert_eq!(
            e.to_string(),
            "cuda:3 requested but torch sees only 2 CUDA device(s) (cuda:0 to cuda:1)"
        );
    }

    #[test]
    fn this_machine_resolves_auto_and_cpu() {
        // Whatever the machine: cpu is the CPU; auto is a device torch sees.
        assert_eq!(DeviceChoice::Cpu.resolve(), Ok(Device::Cpu));
        let auto = DeviceChoice::Auto.resolve().unwrap();
        assert_eq!(auto.is_cuda(), cuda_device_count() > 0);
        assert_eq!(device_name(Device::Cpu), "cpu");
        assert_eq!(device_name(Device::Cuda(1)), "cuda:1");
    }
}

//! Which libtorch device the learner trains on: what this host's libtorch can use
//! ([`DeviceReport::probe`], printed by `mmrl-learner probe` for the launcher), and the
//! configured `run.device` resolved against it ([`resolve`]): `cuda:N` on a host without
//! that device is refused with the key named, before anything starts.

use crate::config::{AgentConfig, ConfigError, RunConfig};

/// What this host's libtorch can use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceReport {
    /// libtorch was built with CUDA, its libraries loaded and a driver answered.
    pub cuda_available: bool,
    /// CUDA devices visible.
    pub device_count: usize,
    /// Each device's name (from `nvidia-smi`; "unknown" where it does not answer).
    pub names: Vec<String>,
}

impl DeviceReport {
    /// Asks libtorch (and, for the names, `nvidia-smi`).
    pub fn probe() -> Self {
        let cuda_available = tch::Cuda::is_available();
        let device_count = if cuda_available {
            usize::try_from(tch::Cuda::device_count()).unwrap_or(0)
        } else {
            0
        };
        // Names only where there are devices to name (no `nvidia-smi` run on a CPU host).
        let listed = if device_count > 0 {
            gpu_names()
        } else {
            Vec::new()
        };
        let names = (0..device_count)
            .map(|i| listed.get(i).cloned().unwrap_or_else(|| "unknown".into()))
            .collect();
        DeviceReport {
            cuda_available,
            device_count,
            names,
        }
    }

    /// One line per fact, `key=value`, as `mmrl-learner probe` prints it.
    pub fn to_lines(&self) -> String {
        let mut text = format!(
            "cuda_available={}\ndevice_count={}\n",
            self.cuda_available, self.device_count
        );
        for (i, name) in self.names.iter().enumerate() {
            text.push_str(&format!("device.{i}={name}\n"));
        }
        text
    }

    /// `cuda:N (<name>)` or `cpu`, as the launcher prints it.
    pub fn describe(&self, device: tch::Device) -> String {
        match device {
            tch::Device::Cuda(i) => {
                format!(
                    "cuda:{i} ({})",
                    self.names.get(i).map_or("unknown", String::as_str)
                )
            }
            _ => "cpu".into(),
        }
    }
}

/// GPU names in index order, as `nvidia-smi` lists them (empty where it does not answer).
fn gpu_names() -> Vec<String> {
    std::process::Command::new("nvidia-smi")
        .args(["--query-gpu=name", "--format=csv,noheader"])
        .output()
        .ok()
        .filter(|out| out.status.success())
        .map(|out| {
            String::from_utf8_lossy(&out.stdout)
                .lines()
                .map(|l| l.trim().to_string())
                .collect()
        })
        .unwrap_or_default()
}

/// The device `run.device` names: `None` for `auto`.
fn named_device(run: &RunConfig) -> Result<Option<tch::Device>, ConfigError> {
    match run.device.as_str() {
        "auto" => Ok(None),
        "cpu" => Ok(Some(tch::Device::Cpu)),
        other => other
            .strip_prefix("cuda:")
            .and_then(|index| index.parse().ok())
            .map(|index| Some(tch::Device::Cuda(index)))
            .ok_or_else(|| {
                ConfigError::Invalid(format!(
                    "learner.run.device {other:?}: use auto, cpu or cuda:N"
                ))
            }),
    }
}

/// `run.device` resolved on this host (see [`resolve`]: a CUDA device this host lacks is
/// refused).
pub fn tch_device(run: &RunConfig) -> Result<tch::Device, ConfigError> {
    resolve(run, &DeviceReport::probe())
}

/// `run.device` resolved on a host that has `report`: `auto` is the first CUDA device
/// where there is one and the CPU otherwise; `cuda:N` must exist.
pub fn resolve(run: &RunConfig, report: &DeviceReport) -> Result<tch::Device, ConfigError> {
    let named = named_device(run)?;
    match named {
        None if report.cuda_available && report.device_count > 0 => Ok(tch::Device::Cuda(0)),
        None => Ok(tch::Device::Cpu),
        Some(tch::Device::Cuda(i)) if !report.cuda_available || i >= report.device_count => {
            Err(ConfigError::Invalid(format!(
                "learner.run.device = {:?}: this host's libtorch has no such CUDA device ({}); \
                 set learner.run.device = \"cpu\" or \"auto\"",
                run.device,
                if report.cuda_available {
                    format!("{} device(s)", report.device_count)
                } else {
                    "no CUDA device: libtorch_cuda not linked, no driver, or no GPU".to_string()
                }
            )))
        }
        Some(device) => Ok(device),
    }
}

/// Whether the agent is sized for a GPU (the papers' sizes): on a CPU one update takes
/// seconds. MERL / SAC: batch ≥ 256 and 1024-wide MLPs; CoRAL: 32 × 32 sub-sequences.
pub fn gpu_sized(agent: &AgentConfig) -> bool {
    match agent {
        AgentConfig::Merl(merl) => {
            merl.ddpg.batch_size >= 256 && merl.network.mlp.hidden_dim >= 1024
        }
        AgentConfig::SacState(sac) => sac.batch_size >= 256 && sac.mlp.hidden_dim >= 1024,
        AgentConfig::Coral(coral) => coral.batch_size >= 32 && coral.sequence_len >= 32,
    }
}

/// A device named on a command line (the benchmarks' `--device`): `cpu`, `cuda` (=
/// `cuda:0`) or `cuda:N`, resolved on this host as `run.device` is (a CUDA device the host
/// lacks is refused).
pub fn parse_device(name: &str) -> Result<tch::Device, ConfigError> {
    let name = if name == "cuda" { "cuda:0" } else { name };
    let run = RunConfig {
        device: name.to_string(),
        ..Default::default()
    };
    match named_device(&run)? {
        None => Err(ConfigError::Invalid(format!(
            "--device {name:?}: use cpu or cuda:N"
        ))),
        Some(_) => resolve(&run, &DeviceReport::probe()),
    }
}

/// Waits for the device's queued work (a no-op on the CPU), so that a timer read after it
/// covers the work, not only its launch.
pub fn synchronize(device: tch::Device) {
    if let tch::Device::Cuda(index) = device {
        tch::Cuda::synchronize(index as i64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cpu_host() -> DeviceReport {
        DeviceReport {
            cuda_available: false,
            device_count: 0,
            names: vec![],
        }
    }

    #[test]
    fn an_unknown_device_name_is_refused_naming_it() {
        let run = crate::config::LearnerConfig::from_toml("[run]\ndevice = \"tpu\"\n")
            .unwrap()
            .run;
        let err = tch_device(&run).unwrap_err();
        assert!(err.to_string().contains("tpu"), "{err}");
    }

    #[test]
    fn cuda_on_a_host_without_it_is_refused_naming_the_key() {
        let run = RunConfig {
            device: "cuda:0".into(),
            ..Default::default()
        };
        let err = resolve(&run, &cpu_host()).unwrap_err().to_string();
        assert!(
            err.contains("learner.run.device") && err.contains("no CUDA device"),
            "{err}"
        );
        let gpu = DeviceReport {
            cuda_available: true,
            device_count: 1,
            names: vec!["H200".into()],
        };
        let run = RunConfig {
            device: "cuda:1".into(),
            ..Default::default()
        };
        assert!(
            resolve(&run, &gpu)
                .unwrap_err()
                .to_string()
                .contains("1 device(s)")
        );
        assert_eq!(
            resolve(
                &RunConfig {
                    device: "cuda:0".into(),
                    ..Default::default()
                },
                &gpu
            )
            .unwrap(),
            tch::Device::Cuda(0)
        );
        assert_eq!(gpu.describe(tch::Device::Cuda(0)), "cuda:0 (H200)");
    }

    #[test]
    fn auto_is_the_first_gpu_or_the_cpu() {
        let run = RunConfig::default();
        assert_eq!(run.device, "auto");
        assert_eq!(resolve(&run, &cpu_host()).unwrap(), tch::Device::Cpu);
        let gpu = DeviceReport {
            cuda_available: true,
            device_count: 2,
            names: vec![],
        };
        assert_eq!(resolve(&run, &gpu).unwrap(), tch::Device::Cuda(0));
        assert_eq!(
            resolve(
                &RunConfig {
                    device: "cpu".into(),
                    ..run
                },
                &gpu
            )
            .unwrap(),
            tch::Device::Cpu
        );
        assert_eq!(cpu_host().describe(tch::Device::Cpu), "cpu");
    }

    #[test]
    fn this_host_probes_cleanly() {
        let report = DeviceReport::probe();
        assert_eq!(report.names.len(), report.device_count);
        assert!(
            report
                .to_lines()
                .starts_with(&format!("cuda_available={}", report.cuda_available))
        );
        if !report.cuda_available {
            assert_eq!(report.device_count, 0);
        }
    }

    #[test]
    fn command_line_devices_parse() {
        assert_eq!(parse_device("cpu").unwrap(), tch::Device::Cpu);
        assert!(parse_device("auto").is_err() && parse_device("tpu").is_err());
        if !tch::Cuda::is_available() {
            assert!(
                parse_device("cuda")
                    .unwrap_err()
                    .to_string()
                    .contains("no CUDA device")
            );
        }
    }

    #[test]
    fn paper_sizes_are_gpu_sized() {
        assert!(gpu_sized(&AgentConfig::Merl(Default::default())));
        let mut small = crate::config::MerlConfig::default();
        small.network.mlp.hidden_dim = 256;
        assert!(!gpu_sized(&AgentConfig::Merl(small)));
    }
}

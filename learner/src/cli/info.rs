//! `learner info`: the libtorch this binary runs on, the CPU, CUDA, and
//! what `--device auto` and `ppo.bf16 = "auto"` pick here.

use std::io::Write;

use crate::run::error::LearnerError;
use crate::train::device::{
    DeviceChoice, cuda_device_count, cuda_library_loaded, device_name, this_cpu, this_cpu_has_bf16,
};
use crate::train::ppo::{Bf16, precision_name};

/// `learner info`: the libtorch this binary loaded, a tensor computed with
/// it, the CPU and its instruction sets, whether the CUDA library is loaded
/// and the devices it sees, the device `--device auto` trains on here and
/// the precision `ppo.bf16 = "auto"` picks on it.
pub fn run(out: &mut impl Write) -> Result<(), LearnerError> {
    let t = tch::Tensor::from_slice(&[1.0f32, 2.0, 3.0]);
    let sum = t.f_sum(tch::Kind::Float)?.f_double_value(&[])?;
    writeln!(out, "dialnav {}", env!("CARGO_PKG_VERSION"))?;
    writeln!(out, "libtorch: loaded, 1 + 2 + 3 = {sum}")?;
    writeln!(
        out,
        "threads: {} intra-op, {} inter-op",
        tch::get_num_threads(),
        tch::get_num_interop_threads()
    )?;
    writeln!(out, "cpu: {}", this_cpu())?;
    writeln!(
        out,
        "mkl: {}, openmp: {}",
        tch::utils::has_mkl(),
        tch::utils::has_openmp()
    )?;
    let library = match cuda_library_loaded() {
        Some(true) => "libtorch_cuda.so loaded",
        Some(false) => "libtorch_cuda.so not loaded",
        None => "libtorch_cuda.so unknown (no /proc/self/maps)",
    };
    let count = cuda_device_count();
    writeln!(
        out,
        "cuda: {library}, {count} device(s) visible, cudnn: {}",
        count > 0 && tch::Cuda::cudnn_is_available()
    )?;
    let auto = DeviceChoice::Auto.resolve()?;
    writeln!(out, "device: --device auto trains on {}", device_name(auto))?;
    let bf16 = Bf16::Auto.resolve_with(auto, this_cpu_has_bf16);
    writeln!(
        out,
        "bf16: ppo.bf16 = \"auto\" computes the update in {} here",
        precision_name(bf16)
    )?;
    Ok(())
}

//! Links libtorch_cuda into this crate's targets where the `nets` feature brings libtorch
//! and setup installed the CUDA torch (see `build_torch_cuda.rs`).
include!("build_torch_cuda.rs");

fn main() {
    if std::env::var_os("CARGO_FEATURE_NETS").is_some() {
        link_torch_cuda();
    }
}

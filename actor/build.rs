//! Links libtorch_cuda where setup installed the CUDA torch (see `shared/build_torch_cuda.rs`).
include!("../shared/build_torch_cuda.rs");

fn main() {
    link_torch_cuda();
}

// Shared by the build scripts of the crates whose targets link libtorch (mmrl-shared with
// its `nets` feature, mmrl-actor, mmrl-learner): `include!`d by each `build.rs`.
//
// torch-sys asks for `-ltorch_cuda` wherever the wheel holds `libtorch_cuda.so`, but
// rustc links with `--as-needed`, and no symbol of ours names that library, so the
// binaries drop it and `tch::Cuda::is_available()` is false on every host (tch-rs issues
// #907, #980). Where deploy/setup.sh installed the CUDA build of torch
// (`$MMRL_NATIVE_DIR/DEVICE` says "cuda"), link it with `--no-as-needed`; with the lean
// CPU install (DEVICE "cpu", or no file) leave it out, since its CUDA dependencies are
// not installed and a binary that needs it would not start.

/// Emits the link arguments for this package's targets, per what setup installed.
fn link_torch_cuda() {
    println!("cargo:rerun-if-env-changed=MMRL_NATIVE_DIR");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let Ok(native) = std::env::var("MMRL_NATIVE_DIR") else { return };
    let marker = std::path::Path::new(&native).join("DEVICE");
    println!("cargo:rerun-if-changed={}", marker.display());
    let device = std::fs::read_to_string(&marker).unwrap_or_default();
    if device.trim() != "cuda" {
        return;
    }
    let lib = std::path::Path::new(&native).join("libtorch").join("lib");
    if !lib.join("libtorch_cuda.so").exists() {
        println!("cargo:warning=setup installed the CUDA torch, but {} has no libtorch_cuda.so", lib.display());
        return;
    }
    println!("cargo:rustc-link-search=native={}", lib.display());
    println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
}

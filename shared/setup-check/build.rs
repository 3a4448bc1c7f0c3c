//! Fails the build at once, with the fix, when `deploy/setup.sh` has not run: without it
//! torch-sys and mujoco-rs fail much later with a C++ header or linker error.

fn main() {
    println!("cargo::rerun-if-env-changed=MMRL_NATIVE_DIR");
    let Some(dir) = std::env::var_os("MMRL_NATIVE_DIR") else {
        panic!(
            "\n\nmmrl: MMRL_NATIVE_DIR is not set: build from the repository (its .cargo/config.toml sets it)\n\n"
        );
    };
    let ready = std::path::Path::new(&dir).join("READY");
    println!("cargo::rerun-if-changed={}", ready.display());
    if !ready.is_file() {
        panic!(
            "\n\nmmrl: libtorch and MuJoCo are not installed ({} is missing).\n\
             Run `deploy/setup.sh` once (deploy/test.sh and deploy/run.sh run it for you): it\n\
             installs them into the repository's .venv/ and takes about a minute.\n\n",
            ready.display()
        );
    }
}

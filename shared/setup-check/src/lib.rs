//! mmrl-setup-check: no code; its build script stops a build that would need libtorch or
//! MuJoCo before `deploy/setup.sh` has installed them, with a message that says so.

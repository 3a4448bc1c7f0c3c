//! `mmrl-replay`: the replay server process (wiring to the iceoryx2 services comes with
//! `mmrl_shared::ipc`).

fn main() -> anyhow::Result<()> {
    Ok(())
}

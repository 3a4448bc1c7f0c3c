//! `mmrl-bridge`: one run over several hosts. The hub host runs the replay server, the
//! learner, the evaluator and `mmrl-bridge hub`; each actor host runs its actors and
//! `mmrl-bridge host`. Between them, Zenoh (TCP, or TLS with mutual authentication); on
//! each host, the run's iceoryx2 services as on one host. Nothing else in the workspace
//! links Zenoh.
//!
//! - [`codec`]: the messages between hosts;
//! - [`link`]: Zenoh keys and session settings;
//! - [`reliable`]: numbered step messages, held until the hub acknowledges them;
//! - [`hub`]: steps in as remote actors, weights / stats / shutdown out;
//! - [`host`]: the host's steps and episodes out, the hub's weights / stats / shutdown in.

mod codec;
mod host;
mod hub;
mod link;
mod reliable;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Result, bail};
use clap::Parser;

/// Command line.
#[derive(Debug, Parser)]
#[command(name = "mmrl-bridge", about = "mmrl cross-host bridge (Zenoh)")]
struct Cli {
    #[command(subcommand)]
    role: RoleCommand,
}

/// Which side of the link this process is.
#[derive(Debug, clap::Subcommand)]
enum RoleCommand {
    /// On the hub host (beside the replay server and the learner).
    Hub(hub::HubArgs),
    /// On an actor host (beside its actors).
    Host(host::HostArgs),
}

/// TLS files of a mutually authenticated link (`deploy/make-certs.sh` makes them); all
/// three or none (plain TCP, for loopback and trusted networks only).
#[derive(Debug, Clone, clap::Args)]
pub struct TlsArgs {
    /// The run's CA certificate (PEM).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// This host's certificate, signed by the CA (PEM).
    #[arg(long)]
    pub tls_cert: Option<PathBuf>,
    /// This host's private key (PEM).
    #[arg(long)]
    pub tls_key: Option<PathBuf>,
}

impl TlsArgs {
    /// The TLS files, if given; an error when only some are, or one is missing.
    pub fn files(&self) -> Result<Option<link::Tls>> {
        match (&self.tls_ca, &self.tls_cert, &self.tls_key) {
            (None, None, None) => Ok(None),
            (Some(ca), Some(certificate), Some(key)) => {
                for path in [ca, certificate, key] {
                    if !path.is_file() {
                        bail!("TLS file {} does not exist", path.display());
                    }
                }
                Ok(Some(link::Tls {
                    ca: ca.clone(),
                    certificate: certificate.clone(),
                    key: key.clone(),
                }))
            }
            _ => bail!("give all of --tls-ca, --tls-cert and --tls-key, or none"),
        }
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if let Err(e) = mmrl_shared::signals::install() {
        eprintln!("mmrl-bridge: installing the signal handlers: {e}");
        return ExitCode::from(2);
    }
    let result = match &cli.role {
        RoleCommand::Hub(args) => hub::run(args),
        RoleCommand::Host(args) => host::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mmrl-bridge: {e:#}");
            ExitCode::from(2)
        }
    }
}

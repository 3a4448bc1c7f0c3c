//! The options of an evaluation of a saved policy (`mmrl eval RUN_DIR`) that the launcher
//! hands through to `mmrl-actor evaluate`: one definition for both command lines.

/// How many episodes, from which seeds, filmed how, and how many steps recorded.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct EpisodeArgs {
    /// Episodes (default: the run's `eval.episodes`).
    #[arg(long)]
    pub episodes: Option<u32>,
    /// Base of the episode seeds (episode i starts from a seed derived from it and i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episodes with a video (`episode-<i>.gif`), from the first.
    #[arg(long, default_value_t = 1)]
    pub videos: u32,
    /// Video frame size in pixels (square); default the observation's.
    #[arg(long)]
    pub video_size: Option<u32>,
    /// Video camera id; default the task's.
    #[arg(long)]
    pub camera: Option<u32>,
    /// Record the first N steps of episode 0 (`record.json`: each step's frame stack,
    /// proprio, state and the policy's action) for checking another implementation of the
    /// policy against this one (`deploy/load_policy.py --check`).
    #[arg(long, default_value_t = 0)]
    pub record: u32,
}

impl EpisodeArgs {
    /// The same options as command-line arguments (what `mmrl-actor evaluate` parses).
    pub fn to_args(&self) -> Vec<String> {
        let mut args = vec![
            "--seed".to_string(),
            self.seed.to_string(),
            "--videos".into(),
            self.videos.to_string(),
            "--record".into(),
            self.record.to_string(),
        ];
        for (flag, value) in [
            ("--episodes", self.episodes),
            ("--video-size", self.video_size),
            ("--camera", self.camera),
        ] {
            if let Some(value) = value {
                args.extend([flag.to_string(), value.to_string()]);
            }
        }
        args
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        episodes: EpisodeArgs,
    }

    #[test]
    fn the_options_survive_the_trip_through_a_command_line() {
        let given = EpisodeArgs {
            episodes: Some(3),
            seed: 9,
            videos: 2,
            video_size: Some(128),
            camera: None,
            record: 5,
        };
        let mut line = vec!["x".to_string()];
        line.extend(given.to_args());
        assert_eq!(Cli::parse_from(line).episodes, given);
        let defaults = Cli::parse_from(["x"]).episodes;
        assert_eq!(
            (
                defaults.episodes,
                defaults.seed,
                defaults.videos,
                defaults.record
            ),
            (None, 0, 1, 0)
        );
    }
}

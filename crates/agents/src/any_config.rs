//! One run configuration of any algorithm (issue 41): `algo = "ppo" | "sac" | "ddpg" | "tdmpc2"`, parsed and
//! validated on one path, from the one preset table ([`crate::presets`]). `bsp train`, `bsp finetune`, their
//! `--resume` and the experiments read configurations through it.
use crate::RunConfig;
use crate::error::AgentError;
use crate::sac::SacRunConfig;
use crate::tdmpc2::TdRunConfig;

/// The algorithms a run configuration names.
pub const ALGOS: [&str; 4] = ["ppo", "sac", "ddpg", "tdmpc2"];

/// A resolved configuration of one of [`ALGOS`] (DDPG's is the off-policy module's, as SAC's).
#[derive(Clone, Debug, PartialEq)]
pub enum AnyConfig {
    Ppo(RunConfig),
    Sac(SacRunConfig),
    Tdmpc2(TdRunConfig),
}

impl AnyConfig {
    /// `text` with the `key=value` overrides `sets` as a configuration of `algo`, validated.
    pub fn parse(algo: &str, text: &str, sets: &[String]) -> Result<Self, AgentError> {
        Ok(match algo {
            "ppo" => AnyConfig::Ppo(RunConfig::parse(text, sets)?),
            "sac" | "ddpg" => AnyConfig::Sac(SacRunConfig::parse(text, sets)?),
            "tdmpc2" => AnyConfig::Tdmpc2(TdRunConfig::parse(text, sets)?),
            a => {
                return Err(AgentError::Config(format!(
                    "algo {a:?}: one of {}",
                    ALGOS.join(", ")
                )));
            }
        })
    }

    /// A recorded configuration (a run's `config.toml`): the algorithm its `algo` key names; PPO's files have
    /// none.
    pub fn parse_recorded(text: &str) -> Result<Self, AgentError> {
        let algo = match crate::config::algo_of(text).as_deref() {
            Some(a @ ("sac" | "ddpg" | "tdmpc2")) => a.to_string(),
            _ => "ppo".to_string(),
        };
        Self::parse(&algo, text, &[])
    }

    /// The algorithm's name ([`ALGOS`]).
    pub fn algo(&self) -> &'static str {
        match self {
            AnyConfig::Ppo(_) => "ppo",
            AnyConfig::Sac(c) if c.is_ddpg() => "ddpg",
            AnyConfig::Sac(_) => "sac",
            AnyConfig::Tdmpc2(_) => "tdmpc2",
        }
    }

    pub fn task(&self) -> &str {
        match self {
            AnyConfig::Ppo(c) => &c.env.task,
            AnyConfig::Sac(c) => &c.env.task,
            AnyConfig::Tdmpc2(c) => &c.env.task,
        }
    }

    pub fn seed(&self) -> u64 {
        match self {
            AnyConfig::Ppo(c) => c.seed,
            AnyConfig::Sac(c) => c.seed,
            AnyConfig::Tdmpc2(c) => c.seed,
        }
    }

    pub fn total_steps(&self) -> usize {
        match self {
            AnyConfig::Ppo(c) => c.total_steps,
            AnyConfig::Sac(c) => c.total_steps,
            AnyConfig::Tdmpc2(c) => c.total_steps,
        }
    }

    /// When and how the run is evaluated.
    pub fn eval(&self) -> &crate::config::EvalConfig {
        match self {
            AnyConfig::Ppo(c) => &c.eval,
            AnyConfig::Sac(c) => &c.eval,
            AnyConfig::Tdmpc2(c) => &c.eval,
        }
    }

    /// The configuration as a run directory records it.
    pub fn to_toml(&self) -> String {
        match self {
            AnyConfig::Ppo(c) => c.to_toml(),
            AnyConfig::Sac(c) => c.to_toml(),
            AnyConfig::Tdmpc2(c) => c.to_toml(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every preset parses through the one path and names its own algorithm back; a recorded file is read as
    /// the algorithm it records; an unknown algorithm is named with the list.
    #[test]
    fn every_preset_parses_on_the_one_path_and_reads_back_as_itself() {
        for algo in ALGOS {
            for task in crate::presets::names(algo) {
                let text = crate::presets::preset(algo, task).unwrap();
                let sets = [format!("env.task={task:?}")];
                let c = AnyConfig::parse(algo, text, &sets).unwrap();
                assert_eq!((c.algo(), c.task()), (algo, task), "{algo} {task}");
                let back = AnyConfig::parse_recorded(&c.to_toml()).unwrap();
                assert_eq!(back, c, "{algo} {task}");
            }
        }
        let e = AnyConfig::parse("a2c", "", &[]).unwrap_err();
        assert!(
            e.to_string().contains("one of ppo, sac, ddpg, tdmpc2"),
            "{e}"
        );
    }
}

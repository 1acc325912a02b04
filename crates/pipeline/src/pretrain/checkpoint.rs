//! The state at a round boundary on disk (`checkpoints/round-NNNNN/`), and its restoration.
use super::{Explorer, Pretrainer, io};
use crate::error::PipelineError;
use bsp_agents::burn_nets::Mlp;
use bsp_agents::ddpg::Ddpg;
use bsp_agents::ppo::Ppo;
use bsp_core::{ObsNormalizer, write_atomic};
use bsp_data::record::DatasetMeta;
use bsp_data::{Dataset, TrajectoryBuffer};
use bsp_nn::optim::{load_moments, save_moments};
use burn::module::Module;
use std::path::Path;

impl Pretrainer {
    /// Writes the whole state after the current round into `dir` (each file atomically).
    pub fn save(&self, dir: &Path) -> Result<(), PipelineError> {
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        bsp_nn::checkpoint::save(&self.learner.dpt, &self.dpt_config, &dir.join("dpt"))?;
        self.normalizer()
            .save(&dir.join("dpt").join("normalizer.json"))?;
        // Either engine's moments, per tensor in the module's order.
        let moments = match &self.learner.host {
            Some(h) => h.adam.export(&h.net.layout.ranges()),
            None => self.learner.optim.export(&self.learner.dpt),
        };
        save_moments(&dir.join("dpt_optim.safetensors"), &moments)?;
        let stats = serde_json::to_vec(&self.learner.intrinsic_stats).expect("serialises");
        write_atomic(&dir.join("intrinsic_stats.json"), &stats).map_err(|e| io(dir, e))?;
        let agent_updates = match &self.explorer {
            Explorer::Ppo(p) => {
                save_module(&p.model, &dir.join("agent.safetensors"))?;
                save_moments(
                    &dir.join("agent_optim.safetensors"),
                    &p.optimizer().export(&p.model),
                )?;
                p.updates
            }
            Explorer::Ddpg { agent, .. } => {
                let nets = DdpgNets::of(agent);
                save_module(&nets, &dir.join("agent.safetensors"))?;
                let [a, c] = agent.moments();
                save_moments(&dir.join("agent_optim.safetensors"), &a)?;
                save_moments(&dir.join("critic_optim.safetensors"), &c)?;
                agent.updates
            }
            Explorer::Random { .. } => 0,
        };
        // Every transition's reward inputs are kept (never read in stage 1): they relabel the data for a task in
        // stage 2 (`finetune.replay_init = "pretraining"`).
        let meta = DatasetMeta::new(
            &self.cfg.env.task,
            self.cfg.algo.name(),
            self.cfg.seed,
            &self.spec,
        );
        Dataset::of(
            meta,
            self.learner.buffer.episodes().iter().cloned().collect(),
        )
        .save(&dir.join("buffer"))?;
        let state = State {
            round: self.round,
            steps: self.steps,
            dpt_updates: self.learner.updates,
            agent_updates,
            buffer_evicted: self.learner.buffer.evicted(),
        };
        write_atomic(
            &dir.join(STATE),
            &serde_json::to_vec_pretty(&state).expect("serialises"),
        )
        .map_err(|e| io(dir, e))
    }

    /// Puts back the state [`Pretrainer::save`] wrote into `dir` (the configuration must be the run's).
    pub fn load(&mut self, dir: &Path) -> Result<(), PipelineError> {
        let text = std::fs::read_to_string(dir.join(STATE)).map_err(|e| io(&dir.join(STATE), e))?;
        let state: State = serde_json::from_str(&text).map_err(|e| io(&dir.join(STATE), e))?;
        let (dpt, cfg) = bsp_nn::checkpoint::load(&dir.join("dpt"), &self.learner.device)?;
        if cfg != self.dpt_config {
            return Err(PipelineError::RunDir(format!(
                "{}: the DPT of this checkpoint is not the configuration's",
                dir.display()
            )));
        }
        let ds = self.spec.obs_dim;
        let normalizer = ObsNormalizer::load(&dir.join("dpt").join("normalizer.json"), ds)?;
        let moments = load_moments(&dir.join("dpt_optim.safetensors"))?;
        self.learner.host = super::learner::Learner::host_for(&self.cfg, &dpt, &self.dpt_config)?;
        match &mut self.learner.host {
            Some(h) => h.adam.import(&h.net.layout.ranges(), moments)?,
            None => self.learner.optim.import(&dpt, moments)?,
        }
        self.learner.dpt = dpt;
        self.learner.updates = state.dpt_updates;
        let p = dir.join("intrinsic_stats.json");
        let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
        self.learner.intrinsic_stats = serde_json::from_str(&text).map_err(|e| io(&p, e))?;
        let data = Dataset::load(&dir.join("buffer"))?;
        let mut buffer = TrajectoryBuffer::new(self.cfg.buffer_capacity);
        for e in data.episodes {
            buffer.push(e)?;
        }
        buffer.set_evicted(state.buffer_evicted);
        self.learner.buffer = buffer;
        match &mut self.explorer {
            Explorer::Ppo(ppo) => {
                let model = load_module(
                    Ppo::init_model(&ppo.cfg, ds, self.spec.act_dim, &self.learner.device)?,
                    &dir.join("agent.safetensors"),
                )?;
                let moments = load_moments(&dir.join("agent_optim.safetensors"))?;
                ppo.restore(model, moments, normalizer, state.steps, state.agent_updates)?;
            }
            Explorer::Ddpg {
                agent,
                normalizer: n,
            } => {
                let fresh = DdpgNets::of(agent);
                let nets = load_module(fresh, &dir.join("agent.safetensors"))?;
                let moments = [
                    load_moments(&dir.join("agent_optim.safetensors"))?,
                    load_moments(&dir.join("critic_optim.safetensors"))?,
                ];
                agent.restore(
                    [
                        nets.actor,
                        nets.critic,
                        nets.target_actor,
                        nets.target_critic,
                    ],
                    moments,
                    state.agent_updates,
                )?;
                *n = normalizer;
            }
            Explorer::Random { normalizer: n } => *n = normalizer,
        }
        self.round = state.round;
        self.steps = state.steps;
        Ok(())
    }
}

const STATE: &str = "state.json";

#[derive(serde::Serialize, serde::Deserialize)]
struct State {
    round: usize,
    steps: usize,
    dpt_updates: usize,
    agent_updates: usize,
    buffer_evicted: usize,
}

/// DDPG's four networks in one checkpoint file.
#[derive(Module, Debug)]
struct DdpgNets {
    actor: Mlp,
    critic: Mlp,
    target_actor: Mlp,
    target_critic: Mlp,
}

impl DdpgNets {
    fn of(agent: &Ddpg) -> Self {
        Self {
            actor: agent.actor.clone(),
            critic: agent.critic.clone(),
            target_actor: agent.target_actor.clone(),
            target_critic: agent.target_critic.clone(),
        }
    }
}

/// A module's weights as safetensors (module-path names), atomically ([`bsp_nn::checkpoint::save_module`]).
pub fn save_module<M: Module>(model: &M, path: &Path) -> Result<(), PipelineError> {
    Ok(bsp_nn::checkpoint::save_module(model, path).map_err(bsp_nn::NnError::from)?)
}

/// Loads weights written by [`save_module`] into `model` ([`bsp_nn::checkpoint::load_module`]).
pub fn load_module<M: Module>(model: M, path: &Path) -> Result<M, PipelineError> {
    Ok(bsp_nn::checkpoint::load_module(model, path).map_err(bsp_nn::NnError::from)?)
}

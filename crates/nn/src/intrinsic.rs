//! The intrinsic reward of spec 3.2.3: for each transition `t` of an episode,
//! `r_t = ||DPT(tau_{t-h+1:t})_{s_{t+1}} - s_{t+1}||^2`, the DPT's next-state query error on the window of the last
//! `h` steps ending at `t`. Windows never reach back across the episode's start: early steps get shorter windows
//! (left-padded and masked), never steps of another episode.
use crate::batch::WindowBatch;
use crate::dpt::Dpt;
use crate::error::NnError;
use crate::objective::next_state_error;
use bsp_core::ObsNormalizer;
use bsp_data::{Episode, TrajectoryBuffer, Window};
use burn::tensor::Device;

/// The window of transition `t` (0-based) with horizon `h`: steps `max(0, t + 1 - h)..=t`.
pub fn window_for(episode: usize, t: usize, horizon: usize) -> Window {
    let len = horizon.min(t + 1);
    Window {
        episode,
        start: t + 1 - len,
        len,
    }
}

/// `[episode.steps()]` intrinsic rewards under `model`, observations normalised by `normalizer` (as the DPT was
/// trained), evaluated `batch` windows at a time.
pub fn intrinsic_rewards(
    model: &Dpt,
    episode: &Episode,
    normalizer: Option<&ObsNormalizer>,
    horizon: usize,
    batch: usize,
    device: &Device,
) -> Result<Vec<f32>, NnError> {
    if horizon == 0 || batch == 0 {
        return Err(NnError::Config(
            "intrinsic reward: horizon and batch must be at least 1".into(),
        ));
    }
    let mut buffer = TrajectoryBuffer::new(episode.steps().max(1));
    buffer.push(episode.clone())?;
    let windows: Vec<Window> = (0..episode.steps())
        .map(|t| window_for(0, t, horizon))
        .collect();
    rewards_for_windows(model, &buffer, &windows, normalizer, batch, device)
}

/// The intrinsic reward of each window's transition (the one after its last step), `batch` windows at a time.
pub fn rewards_for_windows(
    model: &Dpt,
    buffer: &TrajectoryBuffer,
    windows: &[Window],
    normalizer: Option<&ObsNormalizer>,
    batch: usize,
    device: &Device,
) -> Result<Vec<f32>, NnError> {
    let mut out = Vec::with_capacity(windows.len());
    for chunk in windows.chunks(batch.max(1)) {
        let b = WindowBatch::gather(buffer, chunk, normalizer);
        let input = b.input(None, true, device);
        let err = next_state_error(model, &input, b.next_states(device));
        out.extend(
            err.into_data()
                .try_into_vec::<f32>()
                .map_err(|e| NnError::NonFinite(format!("intrinsic reward: {e:?}")))?,
        );
    }
    Ok(out)
}

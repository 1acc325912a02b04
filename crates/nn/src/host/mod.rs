//! Host engines: forward and backward passes written out by hand on `gemm`, in the layout of llm.c's
//! `train_gpt2.c` (pairs of plain functions, `layernorm_forward` beside `layernorm_backward`, shapes `(B,T,C)` in the
//! comments, buffers the caller allocates once). The kernels here serve the PPO MLP engine (`bsp_agents::hostnet`);
//! the layers are the DPT host engine's building blocks (issue 14), each checked against burn's autodiff.
pub mod kernels;
pub mod layernorm;
pub mod linear;
pub mod softmax;

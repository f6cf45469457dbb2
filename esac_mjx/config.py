"""The one frozen config of the trainer. Defaults are the paper protocol (docs/algorithm.md)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

BACKBONES = ("flow", "diffusion", "gaussian")
EXPLORATIONS = ("tide", "ucb", "thompson", "best_of_n", "sample")
CRITIC_MODES = ("independent", "shared")
POLICY_CANDIDATES = ("policy", "reverse")
BOOTSTRAPS = ("scalar", "per_sample", "none")
ACTIVATIONS = ("mish", "relu", "tanh", "swish")
MISH_GRADS = ("autodiff", "closed_form")  # activations.mish_closed_form
PRECISIONS = ("float32", "tf32", "bf16", "bf16_act")
POLICY_SHARINGS = ("independent", "backbone")
EVAL_REDUCES = ("auto", "mean", "min")
FUSED_PRECISIONS = ("tf32", "bf16")  # the ones kernels.fused_mlp computes in (f32 / bf16 operands)
# The Mosaic kernels compute in bf16 whatever these say; bf16_act sets the XLA parts beside them.
MOSAIC_PRECISIONS = ("bf16", "bf16_act")
FUSED_KERNELS = ("triton", "mosaic", "mosaic_approx")  # fused_mlp / mosaic_mlp (approx_math)
FAST_PATHS = ("off", "auto", "on")  # esac_mjx.fastpath
# Fields that change how the same function is computed, not what it is: a checkpoint may be
# resumed with other values (e.g. saved on a CPU, resumed with the fused kernel on a GPU).
EXECUTION_ONLY = ("chain_unroll", "fused_sampling", "fused_kernel", "fused_chain",
                  "hoist_first_layer", "fused_critic", "kernel_warpgroups", "mish_grad",
                  "fast_path",
                  "update_stream", "static_schedule")
KERNEL_WARPGROUPS = (0, 1, 2)  # 0: by each launch's size (kernels_mosaic.pick_warpgroups)
MOSAIC_HIDDEN_STEP, MOSAIC_MAX_HIDDEN = 64, 256  # the Mosaic kernels' tile rows; accumulator cap
# Execution-only fields since removed. Run directories that name them still load and resume:
# whatever value they held, the function computed was the one computed today.
RETIRED_FIELDS = ("chain_layout", "hoist_fit", "kernel_stagger")


def without_retired(fields: dict[str, Any]) -> dict[str, Any]:
    """`fields` (a saved config or its overrides) less RETIRED_FIELDS."""
    return {k: v for k, v in fields.items() if k not in RETIRED_FIELDS}


def mosaic_hidden_ok(hidden: tuple[int, ...] | list[int]) -> bool:
    """Whether the Mosaic kernels run these hidden layers: one width, a multiple of 64 up to 256."""
    return (len(hidden) > 0 and len(set(hidden)) == 1 and hidden[0] % MOSAIC_HIDDEN_STEP == 0
            and hidden[0] <= MOSAIC_MAX_HIDDEN)


def _f(default: Any, doc: str, **kw: Any) -> Any:
    """A dataclass field carrying its one-line doc (the CLI's --help reads it)."""
    if isinstance(default, (list, tuple)):
        return field(default=tuple(default), metadata={"doc": doc, **kw})
    return field(default=default, metadata={"doc": doc, **kw})


@dataclass(frozen=True)
class ESACConfig:
    """Every knob of ESAC / SDAC / SAC in this trainer. Field docs say what each one is."""

    # --- ensemble and backbone
    num_heads: int = _f(5, "K: number of (policy, critic) heads; 1 is SDAC (keeps twin critics)")
    backbone: str = _f("flow", f"generative policy class, one of {BACKBONES}")
    exploration: str = _f("tide", f"acting rule, one of {EXPLORATIONS} ('sample': one policy draw)")
    critic_mode: str = _f("independent", f"importance-weight critics, one of {CRITIC_MODES}: "
                          "head k's pessimistic pair (k, k+1 mod K), or (0, 1) for every head; at "
                          "K <= 2 the two coincide")
    policy_candidates: str = _f("policy", f"Q-weighted loss candidates, one of {POLICY_CANDIDATES}")
    bootstrap: str = _f("scalar", f"per-head loss mask (paper Thm. 1), one of {BOOTSTRAPS}")
    bootstrap_p: float = _f(0.8, "Bernoulli keep probability of the bootstrap mask")
    # --- sampling sizes
    num_particles: int = _f(32, "N: candidates per head when acting and for the TD target's a'")
    num_mc: int = _f(64, "N_mc: Monte Carlo candidates per state in the Q-weighted policy loss")
    denoise_steps: int = _f(20, "T: diffusion / flow network calls per sampled action")
    weight_temperature: float = _f(5.0, "c in softmax(c * q / alpha) of the importance weights")
    # --- critic target
    redq_subset: int = _f(2, "M: size of the random critic subset whose min forms the TD target")
    reward_scale: float = _f(0.2, "multiplies rewards in the TD target (reference code)")
    gamma: float = _f(0.99, "discount factor")
    tau: float = _f(0.005, "Polyak rate of target critics and target policies")
    # --- exploration
    tide_beta0: float = _f(2.0, "beta_0 of TIDE: bonus = beta_0 * max(0, rho_t) * Delta_traj")
    tide_window: int = _f(4096, "W: decisions in TIDE's running Pearson correlation ring")
    ucb_beta: float = _f(1.0, "UCB score = mean_k Q_k + ucb_beta * std_k Q_k")
    noise_scale: float = _f(0.1, "exploration noise std = noise_scale * alpha")
    # --- schedule
    warmup_steps: int = _f(30000, "env steps of uniform random actions before any gradient step")
    batch_size: int = _f(256, "replay minibatch per gradient step")
    buffer_size: int = _f(1_000_000, "replay capacity in transitions per seed (capped at "
                          "num_timesteps)")
    updates_per_step: int = _f(1, "gradient steps per vectorised env step")
    normalize_observations: bool = _f(False, "feed policies and critics (x - mean) / std of "
                                      "running observation statistics (Brax's running_statistics:"
                                      " updated with each iteration's observations before its "
                                      "updates, warm-up included; std floored at 1e-6), unclipped"
                                      " as in Brax's SAC; the replay keeps raw observations")
    reset_pool_size: int = _f(1024, "P > 0: restart finished episodes from P exact env.reset "
                              "states per seed, drawn once from the seed's key and chosen at "
                              "random, so no env step pays for a reset (each restart is an exact "
                              "reset draw, but from a fixed sample of P; Brax reuses one state per "
                              "env); 0: a fresh env.reset on every step, kept where an episode "
                              "ended (SAC 1.45x slower on an H100 at 5 envs). Envs with their own "
                              "auto_reset (Playground) use that instead")
    lagged_updates: bool = _f(False, "True: each iteration's updates sample the replay (and "
                              "use the observation statistics) as they were before that "
                              "iteration's env step, so the env step and the updates share no "
                              "data and update_stream can run them side by side; a departure "
                              "(the newest num_envs transitions wait one iteration to be "
                              "sampled). False: insert, then update, as Brax")
    update_stream: int = _f(0, "n > 0 (needs lagged_updates): the updates run on GPU stream n, "
                            "beside the env step on the default one (jax compute_on "
                            "'gpu_stream:n'; on a GPU XLA_FLAGS must hold "
                            "--xla_gpu_experimental_stream_annotation=true before jax starts; "
                            "nothing changes on a CPU); 0: one stream. The same function, up to "
                            "the float rounding of XLA fusing the call apart")
    static_schedule: bool = _f(False, "True: epochs wholly past warm-up run a program with the "
                               "update schedule fixed when it compiles (which updates take the "
                               "delayed policy step, from the epoch's first gradient step), so "
                               "it holds no conditional for the policy delay, learning or "
                               "acting's warm-up (on a GPU each reads its predicate back to the "
                               "host); the host reads the step counters before each epoch. The "
                               "same function; one more program to compile. False: one program")
    flat_optimizer: bool = _f(False, "True: Adam steps each network's parameters as one flat "
                              "vector (optax.flatten), so its moment updates are one elementwise "
                              "pass, not one per array (on a GPU fewer, larger kernels an update); "
                              "the same arithmetic (up to the float rounding of XLA fusing it "
                              "otherwise), but the optimizer state is laid out flat, so a run "
                              "resumes only with the value it saved. False: per array, as Brax")
    policy_delay: int = _f(2, "critic steps per policy + target update")
    alpha_delay: int = _f(250, "critic steps per temperature update")
    # --- optimisation
    lr: float = _f(3e-4, "initial Adam learning rate of critics and policies")
    lr_final: float = _f(3e-5, "learning rate at the end of training (linear decay)")
    alpha_lr: float = _f(7e-3, "Adam learning rate of log_alpha")
    init_alpha: float = _f(5.0, "initial temperature alpha")
    target_entropy_scale: float = _f(-0.9, "target entropy = target_entropy_scale * action_dim")
    # --- networks
    hidden: tuple[int, ...] = _f((256, 256, 256), "hidden widths of policy nets")
    critic_hidden: tuple[int, ...] = _f((256, 256, 256), "hidden widths of critics")
    activation: str = _f("mish", f"hidden activation, one of {ACTIVATIONS}")
    mish_grad: str = _f("autodiff", f"one of {MISH_GRADS}: how every Mish's gradient is taken "
                        "(the hidden layers' where activation='mish', and the time "
                        "embedding's): 'autodiff' differentiates x tanh(softplus(x)) op by op, "
                        "so the backward pass reads the several arrays each op saved; "
                        "'closed_form' is one formula of x, tanh(sp) + x (1 - tanh(sp)^2) "
                        "sigmoid(x), so each layer saves one (activations.mish_closed_form): the "
                        "same forward bit for bit, the same gradient to float rounding")
    time_embed_dim: int = _f(16, "sinusoidal time-embedding width (-> Dense(2x) -> Mish -> "
                             "Dense(x))")
    flow_time_scale: float = _f(20.0, "flow's t is multiplied by this before the sinusoidal "
                                "embedding")
    precision: str = _f("tf32", f"MLP matmul operands, one of {PRECISIONS}: float32 = exact f32 "
                        "(HIGHEST), tf32 = JAX's GPU default, bf16 = bf16 operands; these "
                        "accumulate in f32 and keep f32 params/activations (identical on CPU for "
                        "f32/tf32); bf16_act = bf16 operands and bf16 hidden activations too (half "
                        "the activation traffic of the memory-bound chains; final outputs stay "
                        "f32; with a Mosaic kernel the no-gradient passes it runs stay bf16 "
                        "operands with f32 accumulation, and the XLA parts, the gradient passes "
                        "among them, hold bf16 activations)")
    chain_unroll: int = _f(1, "lax.scan unroll factor of every T-step sampling chain: 1 keeps a "
                           "loop; T makes it straight-line code (no per-step loop trip on the GPU, "
                           "fusion across steps) at a longer compile; same function either way")
    fused_sampling: bool = _f(False, "run the no-gradient sampling chains (acting, policy-loss "
                              "candidates, TD-target a', TIDE passes) through the fused Pallas MLP "
                              "kernel; needs activation='mish' and precision tf32 or bf16")
    fused_kernel: str = _f("triton", "which kernel fused_sampling runs: 'triton' (any GPU, "
                           "tf32 or bf16), 'mosaic' (Hopper: TMA-streamed weights, wgmma; "
                           "precision bf16, hidden layers of one width, a multiple of 64 up to "
                           "256) or 'mosaic_approx' (the same kernel with Mish on approximate "
                           "exp2 / rsqrt instructions, ~2^-22 relative error, below bf16's)")
    fused_chain: bool = _f(False, "with fused_kernel 'mosaic*' and the flow backbone: each "
                           "no-gradient sampling chain runs whole, all T Euler steps in one "
                           "kernel launch (kernels_chain: x stays on chip between steps), not one "
                           "launch per step; the same function up to the order of the first "
                           "layer's f32 sums; needs prior_scale=0")
    fused_critic: bool = _f(False, "with fused_kernel 'mosaic*': the critic reads taken under no "
                            "gradient (the policy loss's candidate weights and the reverse "
                            "loss's pool, the TD target's Q' and best-of-N, acting's and "
                            "evaluation's scores) run the same Mosaic MLP kernel; the critic "
                            "loss and SAC's actor loss stay differentiable XLA. Needs "
                            "critic_hidden of one width, a multiple of 64 up to 256")
    kernel_warpgroups: int = _f(0, f"one of {KERNEL_WARPGROUPS}: 64-row warpgroups a program "
                                "of the Mosaic kernels; 0 picks for each launch, one where "
                                "128-row programs would fill at most a quarter of the SMs (acting "
                                "at a few envs), else two (kernels_mosaic.pick_warpgroups); "
                                "the same function at every value (rows are independent)")
    hoist_first_layer: bool = _f(False, "the no-gradient sampling chains (acting, policy-loss "
                                 "candidates, TD-target a', TIDE passes) split the policy's first "
                                 "layer: W_s s once per chain per state, W_e e(t) once per step "
                                 "for the whole batch, W_x x per row and step; the same function "
                                 "up to the order of that layer's f32 sum (plain XLA path; not "
                                 "with fused_sampling)")
    fast_path: str = _f("auto", f"one of {FAST_PATHS}: 'on' trains on the fastest measured path, "
                        "for Hopper GPUs: precision bf16 with the Mosaic kernels (fused_sampling, "
                        "fused_kernel 'mosaic_approx', fused_critic, and fused_chain for the flow "
                        "backbone), each where the nets' sizes allow it, whatever those fields "
                        "say; 'auto' (the default) does so on a Hopper GPU for the flow "
                        "backbone (the one its learning-curve parity run covered) and trains as "
                        "set elsewhere; 'off' trains as set. bf16 operands instead of tf32: a "
                        "numerical departure (campaign cells 23 and 24 compare its learning with "
                        "the plain path's at 200k env steps)")
    # --- diffusion schedule
    beta_scale: float = _f(0.8, "DDPM betas = beta_scale * linspace(beta_min, beta_max, T)")
    beta_min: float = _f(1e-4, "first DDPM beta before scaling")
    beta_max: float = _f(0.999, "last DDPM beta before scaling")
    # --- gaussian SAC baseline
    log_std_min: float = _f(-5.0, "Gaussian actor: lower clip of log std")
    log_std_max: float = _f(2.0, "Gaussian actor: upper clip of log std")
    # --- evaluation
    eval_candidates: int = _f(32, "candidates per head in deterministic evaluation")
    # --- Theorem 1's variants (the collapse experiment's arms)
    policy_sharing: str = _f("independent", f"policy parameters across heads, one of "
                             f"{POLICY_SHARINGS}: 'backbone' = f_k = h_k o phi (paper Thm. 1), one "
                             "torso phi tied across the K heads: the time embedding and every "
                             "hidden layer but the last are shared, each head keeps its own last "
                             "hidden layer and output layer (h_k); generative backbones, >= 2 "
                             "hidden layers")
    prior_scale: float = _f(0.0, "randomized prior functions (Osband et al. 2018): each head's "
                            "output plus prior_scale x a fixed, never-trained copy of its network "
                            "with its own init; 0 = off; generative backbones only")
    eval_reduce: str = _f("auto", f"how deterministic evaluation scores the pooled candidates, one "
                          f"of {EVAL_REDUCES}: mean or min over the critics' Q; auto = min of the "
                          "twin critics at K = 1 (SDAC's rule), mean over the K critics at K >= 2 "
                          "(ESAC's rule); the Gaussian actor evaluates its mean action instead")

    def replace(self, **changes: Any) -> ESACConfig:
        return dataclasses.replace(self, **changes)

    @property
    def num_critics(self) -> int:
        """K critics, but twin critics when K = 1 (SDAC)."""
        return max(self.num_heads, 2)

    def __post_init__(self):
        # Sequences may come as lists (a config.json read back): held as tuples, so a config
        # stays hashable and equal to the one it was saved from.
        for f in dataclasses.fields(self):
            if isinstance(getattr(self, f.name), list):
                object.__setattr__(self, f.name, tuple(getattr(self, f.name)))

    @property
    def mosaic_sampling(self) -> bool:
        """Whether the sampling chains run a Mosaic kernel (Hopper GPUs only)."""
        return self.fused_sampling and self.fused_kernel.startswith("mosaic")

    @property
    def chain_scan_unroll(self) -> int:
        """chain_unroll as the chains' lax.scan gets it: at most T (a full unroll)."""
        return min(self.chain_unroll, self.denoise_steps)

    @property
    def tide_points(self) -> tuple[int, ...]:
        """0-based chain step indices n where TIDE measures disagreement: {0, T/4, T/2, 3T/4}."""
        T = self.denoise_steps
        return tuple(sorted({0, T // 4, T // 2, (3 * T) // 4}))

    def validate(self) -> ESACConfig:
        """Raise ValueError naming the field, its value and what is allowed; return self."""
        enums = {
            "backbone": BACKBONES, "exploration": EXPLORATIONS, "critic_mode": CRITIC_MODES,
            "policy_candidates": POLICY_CANDIDATES, "bootstrap": BOOTSTRAPS,
            "activation": ACTIVATIONS, "precision": PRECISIONS, "policy_sharing": POLICY_SHARINGS,
            "eval_reduce": EVAL_REDUCES, "fast_path": FAST_PATHS,
            "kernel_warpgroups": KERNEL_WARPGROUPS, "mish_grad": MISH_GRADS,
        }
        for name, allowed in enums.items():
            v = getattr(self, name)
            if v not in allowed:
                raise ValueError(f"{name}={v!r} is not allowed; choose one of {list(allowed)}")
        positive = ("num_heads", "num_particles", "num_mc", "denoise_steps", "batch_size",
                    "buffer_size", "updates_per_step", "policy_delay", "alpha_delay", "tide_window",
                    "redq_subset", "eval_candidates", "time_embed_dim", "chain_unroll")
        for name in positive:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r} must be an integer >= 1")
        if not isinstance(self.reset_pool_size, int) or self.reset_pool_size < 0:
            raise ValueError(f"reset_pool_size={self.reset_pool_size!r} must be an integer >= 0 "
                             "(0: a fresh reset per restart)")
        for name in ("lagged_updates", "static_schedule", "flat_optimizer"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}={getattr(self, name)!r} must be True or False")
        if (not isinstance(self.update_stream, int) or isinstance(self.update_stream, bool)
                or self.update_stream < 0):
            raise ValueError(f"update_stream={self.update_stream!r} must be an integer >= 0 "
                             "(0: one stream)")
        if self.update_stream and not self.lagged_updates:
            raise ValueError(f"update_stream={self.update_stream} needs lagged_updates=True (the "
                             "default updates read the env step's transitions)")
        if not isinstance(self.normalize_observations, bool):
            raise ValueError(f"normalize_observations={self.normalize_observations!r} must be "
                             "True or False")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps={self.warmup_steps!r} must be >= 0")
        for name in ("bootstrap_p", "gamma", "tau"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v!r} is a probability/rate and must lie in [0, 1]")
        for name in ("lr", "lr_final", "alpha_lr", "init_alpha", "weight_temperature"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be > 0")
        for name in ("hidden", "critic_hidden"):
            v = getattr(self, name)
            if len(v) < 1 or any((not isinstance(h, int)) or h < 1 for h in v):
                raise ValueError(f"{name}={v!r} must be a non-empty tuple of integers >= 1")
        allowed = FUSED_PRECISIONS + (("bf16_act",) if self.mosaic_sampling else ())
        if self.fused_sampling and (self.activation != "mish" or self.precision not in allowed
                                    or self.backbone == "gaussian"):
            raise ValueError(f"fused_sampling=True needs a generative backbone, activation='mish' "
                             f"and precision in {allowed} with fused_kernel="
                             f"{self.fused_kernel!r} (got "
                             f"backbone={self.backbone!r}, activation={self.activation!r}, "
                             f"precision={self.precision!r})")
        if self.fused_kernel not in FUSED_KERNELS:
            raise ValueError(f"fused_kernel={self.fused_kernel!r}; allowed: {FUSED_KERNELS}")
        if self.mosaic_sampling:
            h = self.hidden
            if self.precision not in MOSAIC_PRECISIONS or not mosaic_hidden_ok(h):
                raise ValueError(f"fused_kernel={self.fused_kernel!r} needs precision in "
                                 f"{MOSAIC_PRECISIONS} and "
                                 f"hidden layers of one width, a multiple of 64 up to 256; got "
                                 f"precision={self.precision!r}, hidden={h!r}")
        if self.fused_critic and not (self.mosaic_sampling
                                      and mosaic_hidden_ok(self.critic_hidden)):
            raise ValueError(f"fused_critic=True needs fused_sampling=True, fused_kernel 'mosaic' "
                             f"or 'mosaic_approx' and critic_hidden of one width, a multiple of "
                             f"64 up to 256; got fused_sampling={self.fused_sampling!r}, "
                             f"fused_kernel={self.fused_kernel!r}, "
                             f"critic_hidden={self.critic_hidden!r}")
        if self.fused_chain and not (self.mosaic_sampling and self.backbone == "flow"
                                     and self.prior_scale == 0):
            raise ValueError(f"fused_chain=True needs fused_sampling=True, fused_kernel 'mosaic' "
                             f"or 'mosaic_approx', backbone='flow' and prior_scale=0; got "
                             f"fused_sampling={self.fused_sampling!r}, fused_kernel="
                             f"{self.fused_kernel!r}, backbone={self.backbone!r}, "
                             f"prior_scale={self.prior_scale!r}")
        if self.hoist_first_layer and (self.fused_sampling or self.backbone == "gaussian"):
            raise ValueError(f"hoist_first_layer=True needs a generative backbone and "
                             f"fused_sampling=False (the kernel runs its own first layer); got "
                             f"backbone={self.backbone!r}, fused_sampling={self.fused_sampling!r}")
        if (isinstance(self.prior_scale, bool) or not isinstance(self.prior_scale, (int, float))
                or not 0.0 <= self.prior_scale < float("inf")):
            raise ValueError(f"prior_scale={self.prior_scale!r} must be a finite number >= 0 "
                             "(0: off)")
        for name, on in (("policy_sharing", self.policy_sharing == "backbone"),
                         ("prior_scale", self.prior_scale > 0)):
            if on and self.backbone == "gaussian":
                raise ValueError(f"{name}={getattr(self, name)!r} needs a generative backbone "
                                 "('flow' or 'diffusion'); the Gaussian SAC actor has one head")
        if self.policy_sharing == "backbone" and len(self.hidden) < 2:
            raise ValueError(f"policy_sharing='backbone' needs >= 2 hidden layers (a torso and a "
                             f"head layer); got hidden={self.hidden!r}")
        if self.redq_subset > self.num_critics:
            raise ValueError(f"redq_subset={self.redq_subset} exceeds the number of critics "
                             f"({self.num_critics} for num_heads={self.num_heads}); allowed "
                             f"1..{self.num_critics}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size={self.batch_size} is larger than "
                             f"buffer_size={self.buffer_size}")
        if self.backbone == "gaussian":
            if self.exploration != "sample":
                raise ValueError(f"exploration={self.exploration!r} with backbone='gaussian': "
                                 "the Gaussian SAC baseline only supports exploration='sample'")
        elif self.exploration in ("tide", "ucb") and self.num_heads < 2:
            raise ValueError(f"exploration={self.exploration!r} needs num_heads >= 2 "
                             f"(it measures disagreement across heads); got "
                             f"num_heads={self.num_heads}")
        return self


def field_docs() -> dict[str, str]:
    return {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(ESACConfig)}

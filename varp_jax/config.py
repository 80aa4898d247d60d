"""The run configuration: one frozen dataclass, parsed by ``tyro`` in ``experiments/run.py``.

Fields left at ``None`` take the preset of the task and method (``experiments/presets.py`` holds
the table, with the source of every number); :func:`varp_jax.train.resolve` fills them in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from varp_jax.choices import check_choices

Method = Literal["varp", "rlvlmf", "vlm-score", "pebble", "surf", "sac"]
LabellerName = Literal["auto", "scripted", "oracle", "stochastic", "mistake", "skip", "equal", "myopic",
                       "vlm"]


@dataclass(frozen=True)
class RunConfig:
    """Everything a training run needs. ``python -m experiments.run --help`` lists these fields."""

    task: str = "soccer"
    """Task: drawer-open, soccer, sweep-into, walker, cheetah, any MetaWorld v3 task or dm_control
    domain-task."""
    method: Method = "varp"
    """varp: sketched images + agent term; rlvlmf: final frames, lam=0; vlm-score: the score labeller;
    pebble: lam=0 with fixed-length segments; surf: PEBBLE's schedule with SURF's reward training
    (pseudo-labelled unlabelled pairs, temporal cropping; docs/reward.md); sac: the true reward, no
    preferences."""
    labeller: LabellerName = "auto"
    """Who labels pairs. auto: the scripted teacher (ground-truth preferences), even with an API key in
    the environment: no money is spent unless asked. scripted/oracle: ground truth; stochastic, mistake,
    skip, equal, myopic: B-Pref's noisy teachers; vlm: the vision-language model (the opt-in; its endpoint
    is checked with one cheap request before any work)."""
    lam: float | None = None
    """Weight of the agent term L_agent (0 = PEBBLE / RL-VLM-F). None: the method's preset."""
    agent_term: Literal["paper", "penalise", "relative"] = "paper"
    """Form of the agent term (docs/agent_term.md). paper: the paper's equation, lam * E_pi[-sum_t r]
    (lifts every learned reward toward the tanh ceiling); penalise: lam * E_pi[sum_t r]; relative: a
    hinge on the policy's per-step reward against the preferred labelled segments', blind to a constant
    added to r. lam 0 gives PEBBLE with every form."""
    threshold_u: float | None = None
    """--method surf: keep an unlabelled pair when the member's confidence in its pseudo-label is at
    least this (SURF threshold_u). None: preset (MetaWorld and DMC 0.99)."""
    mu: int | None = None
    """--method surf: unlabelled pairs per labelled pair in a reward minibatch (SURF mu). None: preset (4)."""
    lambda_u: float | None = None
    """--method surf: weight of the unlabelled term (SURF lambda_u). None: preset (1)."""
    inv_label_ratio: int | None = None
    """--method surf: unlabelled pairs drawn per query in each feedback session (SURF inv_label_ratio).
    None: preset (MetaWorld 10, DMC 100)."""
    crop_range: int | None = None
    """--method surf: a crop is up to this many steps longer or shorter than the labelled segment
    (SURF crop_range). None: preset (5)."""
    dataaug_window: int | None = None
    """--method surf: a crop is shifted by up to this many steps (SURF dataaug_window). None: preset (5)."""
    steps: int | None = None
    """Environment steps of the run. None: the task's preset (MetaWorld 1M, DMC 500k)."""
    seed: int = 0
    """Seed of the environments, networks and query sampling."""
    seeds: str | None = None
    """Several seeds in one process, e.g. "0,1,2,3,4": one pool with every seed's environments, the
    learners stacked on a seed axis and updated with jax.vmap; one run directory per seed. With
    --backend mjx the seeds' whole device loops run as one vmapped program (docs/mjx.md)."""
    lams: str | None = None
    """A run group: several values of lam, e.g. "0,0.001,0.01", one run each, zipped with
    --agent-terms (a single value is repeated) and crossed with --seeds; every run of the group
    trains in this one process as --seeds does (docs/seeds.md, "Run groups"). "none" takes the
    method's preset. Run directories: <out>/<name>/s<seed> (--run-names)."""
    agent_terms: str | None = None
    """A run group's agent-term forms, e.g. "paper,paper,relative", zipped with --lams."""
    run_names: str | None = None
    """Names of a run group's variants (one per --lams/--agent-terms entry): run directories
    <out>/<name>/s<seed>. None: lam<lam>-<form>, e.g. lam0.01-relative."""
    out: str | None = None
    """Run directory. None: runs/<task>-<method>-s<seed>."""
    resume: bool = False
    """Continue the run in --out from its latest checkpoint (labels already paid for are reused)."""
    num_envs: int | None = None
    """Parallel environments. None: preset."""
    num_workers: int | None = None
    """Worker processes that step the environments (each steps its share in turn). None: one per
    environment, at most the machine's CPU cores (``--seeds`` counts every seed's environments)."""
    seed_steps: int | None = None
    """Steps of uniformly random actions at the start (B-Pref num_seed_steps). None: preset."""
    unsup_steps: int | None = None
    """Steps of PEBBLE's unsupervised (state-entropy) pre-training after the seed steps. None: preset."""
    num_interact: int | None = None
    """Environment steps between feedback sessions. None: preset."""
    reward_batch: int | None = None
    """Queries per feedback session. None: preset."""
    max_feedback: int | None = None
    """Total query budget. None: preset."""
    reward_epochs: int | None = None
    """Most reward-model epochs per feedback session (B-Pref reward_update; training stops earlier
    once its accuracy exceeds 0.97). None: preset (MetaWorld 10, DMC 50, --small 3)."""
    reset_updates: int | None = None
    """SAC updates right after the first feedback session's critic reset, before the next environment
    step (B-Pref's ``reset_update`` / ``update_after_reset``). None: preset (100, B-Pref's default);
    0: none. CPU backend only (the MJX backend does none)."""
    reward_minibatches: int | None = None
    """A fixed reward-training budget: every feedback session runs exactly this many minibatch steps
    (each member's minibatches cut in turn from its own shuffle of all labelled pairs), so its cost
    stays constant as labels accumulate; --reward-epochs is then unused. None: B-Pref's epochs
    (docs/reward.md). Its effect on learning is not yet measured."""
    reward_dtype: Literal["float32", "bfloat16"] = "float32"
    """Compute dtype of the reward model's layers in training, relabelling and metrics (parameters and
    segment sums stay float32). bfloat16 is meant for the GPU, where whole-episode reward training is
    half of a 1M-step VARP run; not yet measured there. Not with a custom RewardConfig.net."""
    sac_dtype: Literal["float32", "bfloat16"] = "float32"
    """Compute dtype of SAC's layers in its updates (parameters, optimiser state and losses stay
    float32; acting is float32). bfloat16 is ours, meant for the GPU (B-Pref trains in float32);
    ``benchmarks.bench_sac --group`` measures its speed. Its effect on learning is not yet measured."""
    sac_init: Literal["lecun", "orthogonal", "torch"] = "lecun"
    """The SAC networks' layer initialiser: lecun (flax's default, ours), orthogonal (B-Pref's SAC,
    utils.weight_init: orthogonal weights, zero biases) or torch (PyTorch's nn.Linear default)."""
    reward_init: Literal["lecun", "orthogonal", "torch"] = "lecun"
    """The reward members' layer initialiser: lecun (ours), torch (B-Pref's reward model, PyTorch's
    nn.Linear default: weights and biases uniform in +-1/sqrt(fan_in)) or orthogonal. Not with a
    custom RewardConfig.net."""
    segment: Literal["auto", "window", "episode"] = "auto"
    """Segments shown to the labeller: window (50 steps, PEBBLE) or episode (whole episodes, VARP).
    auto: preset."""
    selection: Literal["auto", "uniform", "disagreement", "entropy"] = "auto"
    """Query selection rule (B-Pref). auto: preset."""
    utd: float | None = None
    """SAC gradient steps per environment step. None: 1 on the CPU backend (B-Pref), 1/16 on MJX
    (thousands of environments: fewer, larger-batch-per-step updates; ours)."""
    update_every: int = 50
    """Pool steps between fused SAC calls (each call runs update_every * num_envs * utd steps in one scan)."""
    host_actor: bool | None = None
    """Act with a copy of the policy on the host CPU, refreshed after every SAC call, so that a pool
    step never waits on the accelerator. The same policy; its sampling noise comes from a key stream
    of its own. None: on when JAX's default device is not the CPU."""
    async_updates: bool = False
    """Let each fused SAC call run on the device while the next update_every pool steps are collected
    (useful with the host actor): those steps act with the policy of the call before, so the policy lags
    the data by one more call (at most 2 * update_every pool steps instead of update_every). The
    updates and the data they see are unchanged. Off: B-Pref's order, no extra lag."""
    async_eval: bool = False
    """Run each evaluation in a background thread (its episodes step in the evaluation pool's own worker
    processes) while training goes on, instead of stopping the loop for it. Needs the host actor: the
    evaluated policy is the host actor's copy at the evaluation's step, so the eval rows are the same
    as without it. A checkpoint waits for an evaluation in flight; the last step's runs in the foreground.
    With --backend mjx it needs --mjx-eval host (the default), which evaluates a host copy of the policy."""
    async_feedback: bool = False
    """Do not wait for a feedback session's reward training: its device calls (training, then the
    relabel of the buffer) are queued and the host goes on stepping the environments meanwhile; SAC's
    next call runs after them on the device, so it learns on the new reward as it would without this
    option, and the run's rows are the same. What waits: the metrics row due at the session's step
    (written once the training is done; the checks of its loss too), the following feedback session
    and checkpoints. CPU backend only."""
    eval_every: int | None = None
    """Steps between evaluations with the deterministic policy. None: preset."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    eval_workers: int | None = None
    """Worker processes of the evaluation pool. None: one per evaluation episode, at most the
    machine's CPU cores less one (the one that runs the policy between pool steps), at least 4."""
    checkpoint_every: int | None = None
    """Steps between checkpoints. None: preset."""
    log_every: int | None = None
    """Steps between metrics.jsonl rows. None: 5000 (--small: 500)."""
    small: bool = False
    """A smoke-test size for a CPU, same loop: tiny networks and batches, a short schedule (10k steps
    unless --steps is given; labels from step 400, every 500 steps), a metrics row every 500 steps and
    an evaluation every 1000, so its plots show curves (docs/pipeline.md, "The command line")."""
    scale: Literal["preset", "cpu"] = "preset"
    """Networks, batches and schedule. preset: the task family's (B-Pref's sizes). cpu: a size a 2-core
    CPU trains at a useful rate (SAC and reward nets 2x128, batch 128, utd 0.5, 2 envs; a 100k-step
    horizon with B-Pref's walker feedback schedule scaled to it: varp_jax/presets.py CPU, docs/studies.md
    "The CPU study"). Fields given on the command line still win. Not with --small."""
    compile_cache: str = "runs/jax_cache"
    """Directory of JAX's persistent compilation cache: later runs and --resume reuse compiled
    programs instead of compiling them again. "" turns it off; JAX_COMPILATION_CACHE_DIR, when set,
    takes precedence."""
    image_size: int = 224
    """Width and height of the frames rendered for the labeller."""
    vlm_model: str = "gpt-4o"
    """Model name at the OpenAI-compatible endpoint."""
    vlm_base_url: str | None = None
    """Base URL of an OpenAI-compatible endpoint (vLLM, Ollama, Gemini); None: OpenAI."""
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable that holds the API key (the key is never printed or stored)."""
    goal: str | None = None
    """The task's goal text in the VLM's prompt (e.g. for a gym:<env_id> or registered task). None: the
    task's own file, varp_jax/labelling/prompts/goals/<task>.txt."""
    goal_file: str | None = None
    """A text file holding the goal text (instead of --goal)."""
    max_cost_usd: float | None = 5.0
    """--labeller vlm: stop querying the VLM once the run directory has spent this many US dollars
    (training goes on with the labels it has; the first lines of a run print the cap). None: no cap."""
    max_queries: int | None = None
    """Stop querying the VLM after this many queries."""
    vlm_max_retries: int = 6
    """--labeller vlm: retries of a VLM request on timeouts, connection errors, 429 and 5xx replies
    (exponential backoff from 1 s up to 60 s; at 6 a query that never gets an answer takes about a minute)."""
    vlm_max_failures: int = 8
    """--labeller vlm: after this many queries in a row without a usable answer (failed after the
    client's retries, or unreadable) the run writes a checkpoint and stops with exit code 75
    (--resume continues it). 0: never stop."""
    backend: Literal["cpu", "mjx"] = "cpu"
    """cpu: MuJoCo/dm_control/MetaWorld in worker processes (every task). mjx: walker and cheetah
    batched in MJX on the accelerator, the whole collect-and-learn loop jitted (varp_jax.mjx)."""
    mjx_solver_iterations: int = 10
    """MJX backend: at most this many Newton iterations of the constraint solver (dm_control: 100 to a
    1e-8 tolerance; 10 matches it to 1e-5 on one step, see tests/test_mjx.py)."""
    mjx_ls_iterations: int = 8
    """MJX backend: at most this many line-search iterations per Newton step (20 before 12-19: as
    close to dm_control over 20 control steps and 2.2x the physics time on the CPU; the MJX section)."""
    mjx_stagger: bool = True
    """MJX backend: stagger the episodes. Environment ``j`` of ``B`` starts at control step
    ``j * T // B`` of its first episode (truncated there, as a time limit; it is not stored for
    preferences), so episode ends are spread evenly over time and every feedback session sees
    episodes that ended since the last one. ``--no-mjx-stagger``: every environment of the batch
    starts and ends its episodes together (the behaviour before 12-20)."""
    mjx_eval: Literal["host", "device"] = "host"
    """MJX backend: where evaluations run. host: in dm_control on the CPU (the CPU backend's evaluation
    pool and a host copy of the policy: the reference simulator, the CPU backend's own numbers, and
    --async-eval can run it beside the device loop). device: an MJX rollout inside one jitted call
    (1,000 control steps one after another: 20 to 36 s per walker evaluation on an H200)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        check_choices(self, cli=True)  # a typo in a choice fails here, with the command line's message

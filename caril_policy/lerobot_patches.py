"""Every change CARIL makes to LeRobot's or ``datasets``' own code, each applied only where it is needed.

Each patch replaces or wraps code of the pinned versions (lerobot 0.6.1, datasets 4.8) and relies on
how that code works, so each names the functions it relies on in :data:`PINNED`, with a hash of their
source. A patch whose sources differ from the pinned ones is skipped with a warning (LeRobot then runs
as shipped, slower); ``tests/test_lerobot_patches.py`` fails on any difference, so an upgrade is
re-checked before it ships.

Recording and preparing datasets (measured on 64x64 image datasets, 2 CPU cores; see
benchmarks/README.md):

* :func:`lerobot_speedups`: LeRobot's ``embed_images`` maps ``embed_table_storage`` row by row (~2.3 ms
  per frame); batched it gives the same table at a fraction of the cost. ``datasets.Features.__init__``
  is quadratic in the number of columns, and LeRobot's episode metadata has ~130: a linear build makes
  each metadata load ~5x faster. Both only inside the ``with`` block.
* :func:`cache_task_index`: ``save_episode`` looks the task of every frame up in a pandas DataFrame
  (~0.35 ms a frame); memoised on one metadata instance.
* :func:`quiet_datasets` and :func:`hf_datasets_cache`: no ``datasets`` progress bars, and its Arrow
  cache in a directory deleted afterwards (for throw-away shards), inside the block.

Training: :func:`install_lerobot_train_frame_cache` (run when LeRobot imports the plugin) makes
``lerobot-train`` serve a CARIL policy's training (and eval-split) datasets from decoded frames in
memory (:mod:`caril_policy.frame_cache`), after refusing in one line a dataset the policy cannot use
(:func:`caril_policy.dataset_check.check_training_dataset`) or a Hub download that failed;
:func:`install_lerobot_train_dataset_check` refuses such a dataset, when it is on disk or the Hub is
offline, before any work; any other policy trains as LeRobot ships it.

Bad flags: :func:`install_one_line_config_errors` makes LeRobot's parser print a
:class:`~caril_policy.cli_support.ConfigError` as ``error: <message>`` without draccus' "Could not decode
the value into any of the given types" wrapper (``--policy`` and ``--env`` are unions to draccus).

Evaluation: :func:`install_lerobot_eval_world_check` (run when LeRobot imports the plugin) makes
``lerobot-eval`` refuse, while it parses its flags, to drive a CARIL policy in a ``caril_driving`` world
with another steering range, image size or camera than it was trained with (unless
``--env.allow_world_mismatch=true``), or a CARIL checkpoint whose weights file is damaged; every other
pairing of policy and env runs as LeRobot ships it.

The rover (LeRobot's ``earthrover_mini_plus`` robot), both installed when LeRobot imports the plugin:

* :func:`install_earthrover_sdk_url`: the robot's ``__init__`` hardcodes ``http://localhost:8000`` and never
  reads ``config.sdk_url``; followed by setting it from the config, ``--robot.sdk_url`` works (its default is
  that same URL, so nothing changes without the flag).
* :func:`install_lerobot_rollout_rover_features`: ``lerobot-rollout`` keeps only robot features named
  ``*.pos`` / ``*.vel``, so the rover's ``linear_velocity`` / ``angular_velocity`` action and its telemetry
  (what ``lerobot-record`` stores as ``observation.state``) are dropped and no action can reach it; inside
  ``lerobot-rollout``, ``build_rollout_context`` is rebuilt from its own source with those two filters also
  keeping every scalar feature of an ``earthrover_mini_plus``.

LeRobot's own ACT (``--policy.type=act``) on a camera-only dataset with a 1-D action (CARIL's), both installed
when LeRobot imports the plugin (:func:`install_act_for_driving_datasets`); any other ACT input runs as shipped:

* ``act_scalar_action``: LeRobot stores a feature of shape ``(1,)`` as a scalar column, so a chunk of 1-D
  actions reaches ``ACTPolicy.forward`` as ``(B, chunk)``, not ``(B, chunk, 1)``: the VAE encoder's
  ``Linear(1, dim_model)`` fails (``mat1 and mat2 shapes cannot be multiplied (Bxchunk and 1xdim_model)``) and
  the L1 loss would broadcast to ``(B, chunk, chunk)``. The action gets its last axis back.
* ``act_without_state``: ``ACT.forward`` reads ``batch["observation.state"].device`` even when the policy has no
  state input (``KeyError: 'observation.state'`` in ``lerobot-eval``, and in training with the VAE). Without a
  state input, an empty ``(B, 0)`` tensor on the images' device stands in for it; it is read for its device only.

These, the world check, the training checks and the one-line config errors change behaviour (what is
refused, and how); the others only speed.
"""

from __future__ import annotations
import __future__

import contextlib
import functools
import hashlib
import importlib
import inspect
import logging
import shutil
import sys
import types
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from caril_policy.cli_support import BrokenFileError, ConfigError

EMBED_BATCH_SIZE = 256
LEROBOT_TRAIN = "lerobot.scripts.lerobot_train"
LEROBOT_ROLLOUT = "lerobot.scripts.lerobot_rollout"


@dataclass(frozen=True)
class PinnedSource:
    """A function or class (``"module:qualname"``) a patch relies on, pinned by the hash of its source."""

    target: str
    sha256: str

    def resolve(self):
        module, _, qualname = self.target.partition(":")
        obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
        return obj

    def current_sha256(self) -> str | None:
        try:
            return hashlib.sha256(inspect.getsource(self.resolve()).encode()).hexdigest()[:16]
        except (ImportError, AttributeError, OSError, TypeError):
            return None


PINNED: dict[str, tuple[PinnedSource, ...]] = {
    "batched_embed_images": (PinnedSource("lerobot.datasets.io_utils:embed_images", "071d70e86405f0fb"),),
    "linear_features_init": (PinnedSource("datasets.features.features:Features.__init__", "69afcbbb31ba0f11"),),
    "cache_task_index": (
        PinnedSource("lerobot.datasets.dataset_metadata:LeRobotDatasetMetadata.get_task_index", "f1c3b83d9dba9dc4"),
        PinnedSource("lerobot.datasets.dataset_writer:DatasetWriter.save_episode", "eecfbc6205a3c7b0"),
    ),
    "quiet_datasets": (
        PinnedSource("lerobot.utils.utils:SuppressProgressBars", "2cde26586070b3dd"),
        PinnedSource("datasets.utils.logging:enable_progress_bar", "9cf4b4b9662abcf1"),
    ),
    "frame_cache": (
        PinnedSource("lerobot.scripts.lerobot_train:train", "f2c2f33358951ced"),
        PinnedSource("lerobot.datasets.dataset_reader:DatasetReader.get_item", "9a2e7319df2a8c3d"),
        PinnedSource("lerobot.datasets.dataset_reader:DatasetReader._query_videos", "cbd8ba469df2a2f7"),
        PinnedSource("lerobot.datasets.io_utils:hf_transform_to_torch", "9cd552f68db899c9"),
    ),
    "eval_world_check": (PinnedSource("lerobot.configs.eval:EvalPipelineConfig.__post_init__", "5e0b2b6e2ea219ff"),),
    "one_line_config_errors": (PinnedSource("draccus.parsers.decoding:decode_union", "c908f398203cec87"),),
    "train_dataset_check": (
        PinnedSource("lerobot.configs.train:TrainPipelineConfig.validate", "b4e507cb02352b33"),
        PinnedSource("lerobot.scripts.lerobot_train:train", "f2c2f33358951ced"),
    ),
    "earthrover_sdk_url": (
        PinnedSource("lerobot.robots.earthrover_mini_plus:EarthRoverMiniPlus.__init__", "e33fdb7f23f52e30"),
    ),
    "rollout_rover_features": (PinnedSource("lerobot.rollout.context:build_rollout_context", "a2d8af4e4b2fad47"),),
    "act_scalar_action": (PinnedSource("lerobot.policies.act.modeling_act:ACTPolicy.forward", "651b631d86f650e7"),),
    "act_without_state": (PinnedSource("lerobot.policies.act.modeling_act:ACT.forward", "b07a945bf46ca50a"),),
}


@functools.cache
def patch_applies(name: str) -> bool:
    """True when every source patch ``name`` relies on is the pinned one; else warns (once) and False."""
    changed = [pinned.target for pinned in PINNED[name] if pinned.current_sha256() != pinned.sha256]
    if changed:
        warnings.warn(
            f"CARIL's {name!r} change to LeRobot is skipped: {', '.join(changed)} differ(s) from the pinned "
            "versions it was written for (lerobot 0.6.1, datasets 4.8); LeRobot runs as installed",
            RuntimeWarning,
            stacklevel=2,
        )
    return not changed


# ----------------------------------------------------------------------------------------------
# recording and preparing


def _embed_images_batched(dataset):
    """``lerobot.datasets.io_utils.embed_images`` with ``batched=True`` (same output table)."""
    from datasets.table import embed_table_storage

    fmt = dataset.format
    dataset = dataset.with_format("arrow")
    dataset = dataset.map(embed_table_storage, batched=True, batch_size=EMBED_BATCH_SIZE)
    return dataset.with_format(**fmt)


def _features_init_linear(*args, **kwargs):
    """``datasets.Features.__init__`` with the decodable-columns table computed once, not per column.

    The original assigns every column through ``__setitem__``, which ``keep_features_dicts_synced``
    follows with a full ``require_decoding`` pass over ALL columns: quadratic in the number of
    columns. Same resulting object, built in one pass.
    """
    import datasets.features.features as features_module

    self, *args = args
    dict.__init__(self, *args, **kwargs)

    def _check_old_list(feature):  # backward compatibility with datasets<4: [feature] -> List(feature)
        if isinstance(feature, list):
            return features_module.List(features_module._visit(feature[0], _check_old_list))
        return feature

    for column_name, feature in list(dict.items(self)):
        dict.__setitem__(self, column_name, features_module._visit(feature, _check_old_list))
    self._column_requires_decoding = {
        col: features_module.require_decoding(feature) for col, feature in dict.items(self)
    }


@contextlib.contextmanager
def lerobot_speedups() -> Iterator[None]:
    """Within the block, LeRobot embeds PNG bytes into parquet in batches instead of row by row and
    ``datasets.Features`` are built in linear time; both give the same results (tested), faster."""
    import datasets.features.features as features_module
    import lerobot.datasets.dataset_writer as dataset_writer
    import lerobot.datasets.io_utils as io_utils

    originals = (dataset_writer.embed_images, io_utils.embed_images, features_module.Features.__init__)
    if patch_applies("batched_embed_images"):
        dataset_writer.embed_images = _embed_images_batched
        io_utils.embed_images = _embed_images_batched
    if patch_applies("linear_features_init"):
        features_module.Features.__init__ = _features_init_linear
    try:
        yield
    finally:
        dataset_writer.embed_images, io_utils.embed_images, features_module.Features.__init__ = originals


def cache_task_index(meta) -> None:
    """Memoise ``meta.get_task_index`` on this metadata instance.

    ``DatasetWriter.save_episode`` looks the task of every FRAME up in a pandas DataFrame
    (``tasks.loc[task]``, ~0.35 ms a call: more than a 64x64 env step). A task's index never
    changes once assigned, so known answers are cached; unknown tasks (``None``) are not.
    """
    if not patch_applies("cache_task_index"):
        return
    lookup = meta.get_task_index
    known: dict[str, int] = {}

    def get_task_index(task: str) -> int | None:
        index = known.get(task)
        if index is None:
            index = lookup(task)
            if index is not None:
                known[task] = index
        return index

    meta.get_task_index = get_task_index


@contextlib.contextmanager
def quiet_datasets() -> Iterator[None]:
    """Within the block, ``datasets`` shows no progress bars (LeRobot's own bars stay).

    LeRobot's ``SuppressProgressBars`` (around every parquet load) re-enables them on exit, so its
    ``enable_progress_bar`` is made a no-op for the duration of the block.
    """
    import datasets
    import datasets.utils.logging as datasets_logging

    bars = datasets.is_progress_bar_enabled()
    enable = datasets_logging.enable_progress_bar
    datasets.disable_progress_bars()
    if patch_applies("quiet_datasets"):
        datasets_logging.enable_progress_bar = lambda: None
    try:
        yield
    finally:
        datasets_logging.enable_progress_bar = enable
        if bars:
            datasets.enable_progress_bars()


@contextlib.contextmanager
def hf_datasets_cache(path: Path) -> Iterator[Path]:
    """Within the block, ``datasets`` writes its Arrow cache under ``path`` (removed on exit).

    ``datasets.Dataset.from_parquet`` (used by LeRobot to load data and episode metadata) copies every
    parquet file it reads into an Arrow cache under ``~/.cache/huggingface/datasets``; for throw-away
    shards that cache is pure waste.
    """
    import datasets.config

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    original = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = path
    try:
        with quiet_datasets():
            yield path
    finally:
        datasets.config.HF_DATASETS_CACHE = original
        shutil.rmtree(path, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# training


def _script_module(name: str = LEROBOT_TRAIN):
    """The LeRobot script module ``name`` when this process runs it (as its console script or ``-m``)."""
    main = sys.modules.get("__main__")
    if getattr(getattr(main, "__spec__", None), "name", None) == name:
        return main
    return sys.modules.get(name)


def _wrap(owner, name: str, patch: str, around) -> bool:
    """Replace ``owner.<name>`` by ``around(original, *args, **kwargs)``; once (a wrapped one is recognised)
    and only when :func:`patch_applies` to ``patch``. True if installed."""
    original = getattr(owner, name)
    if getattr(original, "_caril_patch", None) == patch:
        return True
    if not patch_applies(patch):
        return False

    @functools.wraps(original)
    def wrapped(*args, **kwargs):
        return around(original, *args, **kwargs)

    wrapped._caril_patch = patch
    setattr(owner, name, wrapped)
    return True


def _follow(owner, name: str, patch: str, after) -> bool:
    """:func:`_wrap` ``owner.<name>`` so that it is followed by ``after(result, *args)``."""

    def around(original, *args, **kwargs):
        result = original(*args, **kwargs)
        after(result, *args)
        return result

    return _wrap(owner, name, patch, around)


def refuse(message: str):
    """End the command as LeRobot's parser ends it for a bad flag: ``error: <message>`` on stderr, exit code 1."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(1)


def _is_caril(cfg) -> bool:
    from caril_policy.configuration_caril import CarilConfig

    return isinstance(getattr(cfg, "policy", None), CarilConfig)


def install_one_line_config_errors() -> bool:
    """Make draccus' union decoder pass a :class:`~caril_policy.cli_support.ConfigError` through as it is
    (``error: --policy.x ...``) instead of under "Could not decode the value into any of the given types:"
    and the union member's name. Every other decoding error reads as draccus writes it. True if installed."""
    import draccus.parsers.decoding as decoding
    from draccus.utils import DecodingError

    def around(original, *types):
        decode = original(*types)

        def decode_naming_config_errors(raw_value, path=()):
            try:
                return decode(raw_value, path)
            except ConfigError:
                raise
            except DecodingError as error:
                if isinstance(error.__cause__, ConfigError):
                    raise error.__cause__ from None
                raise

        return decode_naming_config_errors

    return _wrap(decoding, "decode_union", "one_line_config_errors", around)


def install_lerobot_train_dataset_check() -> bool:
    """Inside ``lerobot-train``, follow ``TrainPipelineConfig.validate`` (the first thing ``train`` does, once
    ``--policy.path`` / ``--resume`` are resolved) with
    :func:`~caril_policy.dataset_check.lerobot_train_dataset_problem` for a CARIL policy: a dataset it cannot
    use, a damaged or (offline) incomplete local copy, or an offline Hub, end the command in one line
    (:func:`refuse`) before the accelerator, the dataset, the frame cache or the policy is made. True if installed."""
    module = _script_module(LEROBOT_TRAIN)
    if module is None:
        return False
    from lerobot.configs.train import TrainPipelineConfig

    def check(_, cfg) -> None:
        if _is_caril(cfg):
            from caril_policy.dataset_check import lerobot_train_dataset_problem

            problem = lerobot_train_dataset_problem(cfg.dataset, cfg.policy)
            if problem is not None:
                refuse(problem)

    return _follow(TrainPipelineConfig, "validate", "train_dataset_check", check)


def install_lerobot_train_frame_cache() -> bool:
    """Inside ``lerobot-train``, wrap its ``make_train_eval_datasets`` so that, for a CARIL policy, a failed Hub
    download and a dataset the policy cannot use end in one line (:func:`refuse`), and its datasets get a
    decoded-frame cache (:func:`caril_policy.frame_cache.attach_frame_cache`). True if installed."""
    module = _script_module(LEROBOT_TRAIN)
    if module is None or not hasattr(module, "make_train_eval_datasets"):
        return False

    def make_for_caril(original, cfg, *args, **kwargs):
        if not _is_caril(cfg):
            return original(cfg, *args, **kwargs)
        from caril_policy.dataset_check import check_training_dataset
        from caril_policy.frame_cache import attach_frame_cache

        try:
            made = original(cfg, *args, **kwargs)
        except Exception as error:
            problem = _hub_problem(error)
            if problem is None:
                raise
            refuse(
                f"--dataset.repo_id={cfg.dataset.repo_id}: cannot get the dataset from the Hub ({problem}); "
                "check the repo id and the network, or pass --dataset.root=<a local LeRobot dataset>"
            )
        datasets = [dataset for dataset in made if dataset is not None]
        for dataset in datasets:
            try:
                check_training_dataset(cfg.policy, dataset.meta.features)
            except (ValueError, FileNotFoundError, RuntimeError) as error:
                refuse(
                    f"--dataset.repo_id={cfg.dataset.repo_id}: the CARIL policy cannot train on this dataset: {error}"
                )
        for dataset in datasets:
            attach_frame_cache(dataset)
        return made

    installed = _wrap(module, "make_train_eval_datasets", "frame_cache", make_for_caril)
    if installed:
        logging.getLogger(__name__).debug("lerobot-train: CARIL frame cache installed")
    return installed


def _hub_problem(error: BaseException) -> str | None:
    """The last line of the first Hugging Face Hub or network error in ``error``'s chain, else None."""
    while error is not None:
        if type(error).__module__.startswith(("huggingface_hub", "httpx", "requests")) or isinstance(
            error, ConnectionError
        ):
            lines = [line for line in str(error).splitlines() if line.strip()]
            return f"{type(error).__name__}: {lines[-1] if lines else ''}".rstrip(": ")
        error = error.__cause__ or error.__context__
    return None


# ----------------------------------------------------------------------------------------------
# evaluation


def install_lerobot_eval_world_check() -> bool:
    """Follow ``EvalPipelineConfig.__post_init__`` (where lerobot-eval loads ``--policy.path``) with the
    ``caril_driving`` env config's :meth:`~caril_policy.sim.lerobot_env.CarilDrivingEnvConfig.check_policy`,
    so that a CARIL policy and a driving world it was not trained in are refused while the command line is
    parsed (``error: ...``, exit code 1), before any env, policy or rollout is made; so is a CARIL checkpoint
    whose ``model.safetensors`` is damaged (:func:`~caril_policy.modeling_caril.check_checkpoint_weights`).
    LeRobot has no hook that sees both configs: ``make_env`` and ``get_env_processors`` get the env's only,
    ``make_policy`` does not pass it on. True if installed."""
    from lerobot.configs.eval import EvalPipelineConfig

    def check(_, config) -> None:
        from caril_policy.sim.lerobot_env import CarilDrivingEnvConfig

        if _is_caril(config) and config.policy.pretrained_path is not None:
            from caril_policy.modeling_caril import check_checkpoint_weights

            try:
                check_checkpoint_weights(config.policy.pretrained_path)
            except BrokenFileError as error:
                raise ConfigError(f"--policy.path: {error}") from None
        if isinstance(config.env, CarilDrivingEnvConfig):
            config.env.check_policy(config.policy)

    return _follow(EvalPipelineConfig, "__post_init__", "eval_world_check", check)


# ----------------------------------------------------------------------------------------------
# the rover

ROVER_ROBOTS = frozenset({"earthrover_mini_plus"})  # robots whose every scalar feature is state or action
# (LeRobot's line, CARIL's line) in build_rollout_context
ROLLOUT_FILTERS = (
    (
        'if isinstance(v, tuple) or (v is float and k.endswith((".pos", ".vel")))',
        'if isinstance(v, tuple) or (v is float and (k.endswith((".pos", ".vel")) or robot.name in _CARIL_ROVERS))',
    ),
    (
        'action_features_hw = {k: v for k, v in robot.action_features.items() if k.endswith((".pos", ".vel"))}',
        "action_features_hw = {k: v for k, v in robot.action_features.items() "
        'if k.endswith((".pos", ".vel")) or robot.name in _CARIL_ROVERS}',
    ),
)


def install_earthrover_sdk_url() -> bool:
    """Follow ``EarthRoverMiniPlus.__init__`` by ``self.sdk_base_url = config.sdk_url`` (see the module docs).
    True if installed."""
    from lerobot.robots.earthrover_mini_plus import EarthRoverMiniPlus

    def apply(_, robot, config, *args) -> None:
        robot.sdk_base_url = config.sdk_url.rstrip("/")

    return _follow(EarthRoverMiniPlus, "__init__", "earthrover_sdk_url", apply)


def install_lerobot_rollout_rover_features() -> bool:
    """Inside ``lerobot-rollout``, replace ``build_rollout_context`` (in ``lerobot.rollout.context``, the
    ``lerobot.rollout`` package and the script) by a function compiled from its own source with the two feature
    filters of :data:`ROLLOUT_FILTERS` widened for :data:`ROVER_ROBOTS` (same file and line numbers, so
    tracebacks and ``inspect`` show LeRobot's code). True if installed."""
    script = _script_module(LEROBOT_ROLLOUT)
    if script is None or not hasattr(script, "build_rollout_context"):
        return False
    import lerobot.rollout
    import lerobot.rollout.context as context

    if getattr(context.build_rollout_context, "_caril_patch", None) == "rollout_rover_features":
        return True
    if not patch_applies("rollout_rover_features"):
        return False
    original = context.build_rollout_context
    source = inspect.getsource(original)
    for lerobot_line, caril_line in ROLLOUT_FILTERS:
        if source.count(lerobot_line) != 1:  # cannot happen with the pinned source; never patch blindly
            return False
        source = source.replace(lerobot_line, caril_line)
    padded = "\n" * (original.__code__.co_firstlineno - 1) + source
    compiled: dict = {}
    flags = __future__.annotations.compiler_flag
    code = compile(padded, inspect.getsourcefile(original), "exec", flags=flags, dont_inherit=True)
    exec(code, dict(vars(context)), compiled)
    context._CARIL_ROVERS = ROVER_ROBOTS
    built = compiled["build_rollout_context"]
    patched = types.FunctionType(built.__code__, vars(context), original.__name__, original.__defaults__)
    patched.__kwdefaults__, patched.__doc__ = original.__kwdefaults__, original.__doc__
    patched.__qualname__, patched.__annotations__ = original.__qualname__, original.__annotations__
    patched._caril_patch = "rollout_rover_features"
    for owner in (context, lerobot.rollout, script):
        owner.build_rollout_context = patched
    logging.getLogger(__name__).debug("lerobot-rollout: earthrover features kept")
    return True


# ----------------------------------------------------------------------------------------------
# LeRobot's ACT on CARIL's datasets


def install_act_for_driving_datasets() -> bool:
    """Wrap ``ACTPolicy.forward`` (a 1-D action chunk gets its action axis back) and ``ACT.forward`` (an empty
    stand-in ``observation.state`` when the policy has none), see the module docs. True if both are installed."""
    import torch
    from lerobot.policies.act.modeling_act import ACT, ACTPolicy
    from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

    def policy_forward(original, policy, batch, *args, **kwargs):
        action = batch.get(ACTION)
        if isinstance(action, torch.Tensor) and action.ndim == 2 and tuple(policy.config.action_feature.shape) == (1,):
            batch = {**batch, ACTION: action.unsqueeze(-1)}
        return original(policy, batch, *args, **kwargs)

    def model_forward(original, model, batch, *args, **kwargs):
        if OBS_STATE not in batch and model.config.robot_state_feature is None:
            reference = batch[OBS_IMAGES][0] if OBS_IMAGES in batch else batch[OBS_ENV_STATE]
            batch = {**batch, OBS_STATE: reference.new_empty((reference.shape[0], 0))}
        return original(model, batch, *args, **kwargs)

    scalar = _wrap(ACTPolicy, "forward", "act_scalar_action", policy_forward)
    return _wrap(ACT, "forward", "act_without_state", model_forward) and scalar

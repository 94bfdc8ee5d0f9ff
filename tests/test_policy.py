"""CarilConfig validation, the network, weights loading, forward/select_action and save/load."""

import json
from urllib.error import URLError

import pytest
import torch
import torchvision
from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.factory import make_policy
from lerobot.utils.constants import ACTION
from safetensors.torch import save_file

from caril_policy import CarilConfig, CarilPolicy, correct_steering
from caril_policy.cli_support import BrokenFileError, ConfigError
from caril_policy.steering import steering_scale_from_quantiles, steering_to_bin, to_model_units
from tests.synthetic import STEERING_SCALE, pilotnet_policy, write_steering_dataset

IMAGE = "observation.images.front"


def config(image_keys=(IMAGE,), action_shape=(1,), size=64, **overrides) -> CarilConfig:
    kwargs = {
        "backbone": "pilotnet",
        "pretrained_backbone_weights": None,
        "device": "cpu",
        "steering_scale": STEERING_SCALE,
        "input_features": {key: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for key in image_keys},
        "output_features": {ACTION: PolicyFeature(FeatureType.ACTION, action_shape)},
    }
    return CarilConfig(**{**kwargs, **overrides})


def confidently_right(policy: CarilPolicy) -> CarilPolicy:
    """Bias the classifier to be sure of the rightmost bin: with a near-zero regression, that is case 2."""
    with torch.no_grad():
        policy.model.classification_head[-1].bias[10] = 30.0
    return policy


def batch_of(dataset, n: int = 8) -> dict:
    frames = [dataset[i] for i in range(n)]
    return {key: torch.stack([f[key] for f in frames]) for key in (IMAGE, ACTION)}


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"correction_tau": 0.0}, r"--policy.correction_tau must be in \(0, 1\], got 0.0"),
        ({"correction_tau": 1.5}, r"--policy.correction_tau must be in \(0, 1\], got 1.5"),
        ({"correction_low_confidence": 2.0}, r"--policy.correction_low_confidence must be in \(0, 1\]"),
        ({"num_bins": 1}, "--policy.num_bins must be at least 2, got 1"),
        ({"backbone": "vgg16"}, "--policy.backbone is 'vgg16'; choose one of resnet50, resnet18, pilotnet"),
        ({"correction_mode": "mean"}, "--policy.correction_mode is 'mean'; choose one of sampled, expected"),
        ({"correction_samples": 0}, "--policy.correction_samples must be at least 1"),
        ({"pretrained_backbone_weights": "imagenet"}, "--policy.pretrained_backbone_weights: pilotnet is trained"),
        (
            {"backbone": "resnet18", "pretrained_backbone_weights": "NoSuch_Weights.X"},
            "--policy.pretrained_backbone_weights: unknown torchvision weights",
        ),
        (
            {"backbone": "resnet18", "pretrained_backbone_weights": "ResNet50_Weights.IMAGENET1K_V1"},
            "do not belong",
        ),
        ({"backbone": "resnet18", "frozen_backbone_units": 2}, "--policy.frozen_backbone_units is 2 without"),
        ({"backbone": "resnet18", "frozen_backbone_units": -1}, "--policy.frozen_backbone_units must be >= 0"),
        ({"fc_dims": []}, "--policy.fc_dims must be a non-empty list"),
        ({"head_dim": 0}, "--policy.head_dim must be positive"),
        ({"dropout": 1.0}, r"--policy.dropout must be in \[0, 1\)"),
        ({"regression_loss_weight": -1.0}, "--policy.regression_loss_weight must be >= 0"),
        ({"steering_scale": -1.0}, "--policy.steering_scale must be positive"),
        (
            {
                "normalization_mapping": {
                    "VISUAL": NormalizationMode.MEAN_STD,
                    "ACTION": NormalizationMode.MEAN_STD,
                }
            },
            r"--policy.normalization_mapping\['ACTION'\] must be IDENTITY",
        ),
    ],
)
def test_config_rejects_bad_values_naming_the_flag(overrides, message):
    with pytest.raises(ConfigError, match=message):
        config(**overrides)


def test_tau_of_one_is_allowed():
    assert config(correction_tau=1.0).correction_tau == 1.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"image_keys": ()}, "no image feature was given"),
        (
            {"image_keys": ("observation.images.left", "observation.images.rear")},
            r"several image features \['observation.images.left', 'observation.images.rear'\] and none is "
            r"observation.images.front: choose the camera to drive from with --policy.image_key",
        ),
        ({"image_keys": (IMAGE,), "image_key": "observation.images.rear"}, "is not an image feature"),
        ({"action_shape": (2,)}, "the action must be 1-dimensional steering, got shape \\(2,\\)"),
        ({"size": 40}, "too small for pilotnet"),
        ({"steering_scale": None}, "steering_scale is not set"),
    ],
)
def test_policy_rejects_bad_features(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CarilPolicy(config(**kwargs))


def test_policy_reads_any_image_key_and_a_chosen_one():
    assert CarilPolicy(config(image_keys=("observation.image",))).image_key == "observation.image"
    two = config(image_keys=(IMAGE, "observation.images.rear"), image_key="observation.images.rear")
    assert CarilPolicy(two).image_key == "observation.images.rear"
    assert CarilPolicy(config(image_keys=("observation.images.rear", IMAGE))).image_key == IMAGE  # front by default


def test_architecture_follows_the_paper():
    net = CarilPolicy(config()).model
    linear = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linear[1:]] == [
        (256, 128),
        (128, 64),
        (64, 1),
        (128, 64),
        (64, 11),
    ]
    assert {m.p for m in net.modules() if isinstance(m, torch.nn.Dropout)} == {0.3}
    assert sum(isinstance(m, torch.nn.Dropout) for m in net.modules()) == 4


def test_backbone_weights_load_from_a_local_file(tmp_path):
    reference = torchvision.models.resnet18()
    state = reference.state_dict()
    torch.save(state, tmp_path / "resnet18.pth")
    save_file(state, tmp_path / "resnet18.safetensors")
    for name in ("resnet18.pth", "resnet18.safetensors"):
        policy = CarilPolicy(config(backbone="resnet18", pretrained_backbone_weights=str(tmp_path / name)))
        stem_conv = policy.model.encoder.units[0][0]
        assert torch.equal(stem_conv.weight, state["conv1.weight"])
        last_block = policy.model.encoder.units[-1]
        assert torch.equal(last_block.conv2.weight, state["layer4.1.conv2.weight"])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        CarilPolicy(config(backbone="resnet18", pretrained_backbone_weights=str(tmp_path / "missing.pth")))


def test_backbone_weights_of_another_architecture_name_the_file_and_the_backbone(tmp_path):
    weights = tmp_path / "resnet34.safetensors"
    save_file(torchvision.models.resnet34().state_dict(), weights)
    message = rf"backbone weights {weights} are not resnet18 weights \(--policy.backbone\): .* are unexpected"
    with pytest.raises(ValueError, match=message):
        CarilPolicy(config(backbone="resnet18", pretrained_backbone_weights=str(weights)))


def fail_download(*args, **kwargs):
    raise URLError("no network")


def test_unreachable_torchvision_weights_give_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", fail_download)
    with pytest.raises(RuntimeError, match=r"could not fetch the torchvision weights ResNet18_Weights\.IMAGENET1K_V1"):
        CarilPolicy(config(backbone="resnet18", pretrained_backbone_weights="imagenet"))


def test_loading_a_checkpoint_never_fetches_backbone_weights(monkeypatch, tmp_path):
    torch.save(torchvision.models.resnet18().state_dict(), tmp_path / "r18.pth")
    policy = CarilPolicy(config(backbone="resnet18", pretrained_backbone_weights=str(tmp_path / "r18.pth")))
    policy.save_pretrained(tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    saved["pretrained_backbone_weights"] = "imagenet"
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(saved))
    monkeypatch.setattr(torchvision.models._api, "load_state_dict_from_url", fail_download)
    loaded = CarilPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.pretrained_backbone_weights == "imagenet"
    assert torch.equal(loaded.model.encoder.units[0][0].weight, policy.model.encoder.units[0][0].weight)


def test_resnet50_freezes_the_papers_leading_layers(tmp_path):
    torch.save(torchvision.models.resnet50().state_dict(), tmp_path / "r50.pth")
    policy = CarilPolicy(config(backbone="resnet50", pretrained_backbone_weights=str(tmp_path / "r50.pth"), size=96))
    encoder = policy.model.encoder
    assert policy.config.frozen_backbone_units == 11  # stem + stage 2 (3 blocks) + stage 3 (4) + 3 of stage 4
    assert len(encoder.units) == 1 + 16
    frozen = [all(not p.requires_grad for p in unit.parameters()) for unit in encoder.units]
    assert frozen == [True] * 11 + [False] * 6
    policy.train()
    assert not encoder.units[10].training and encoder.units[11].training
    trainable = {id(p) for p in policy.get_optim_params()}
    assert all(id(p) not in trainable for p in encoder.units[:11].parameters())
    assert all(id(p) in trainable for p in policy.model.trunk.parameters())


def test_forward_is_the_weighted_loss_with_labels_from_the_scaled_target(steering_dataset):
    policy = CarilPolicy(config(regression_loss_weight=0.3, classification_loss_weight=0.7))
    batch = batch_of(steering_dataset)
    policy.eval()
    loss, info = policy.forward(batch)
    regression, logits = policy.model(batch[IMAGE])
    target = to_model_units(batch[ACTION], STEERING_SCALE)
    labels = steering_to_bin(target, policy.bin_edges)
    mse = torch.nn.functional.mse_loss(regression, target)
    cross_entropy = torch.nn.functional.cross_entropy(logits, labels)
    assert loss.item() == pytest.approx(0.3 * mse.item() + 0.7 * cross_entropy.item(), rel=1e-5)
    assert info["mse"] == pytest.approx(mse.item(), rel=1e-5)
    assert info["cross_entropy"] == pytest.approx(cross_entropy.item(), rel=1e-5)
    assert info["accuracy"] == pytest.approx((logits.argmax(1) == labels).float().mean().item())
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (8,) and per_sample.mean().item() == pytest.approx(loss.item(), rel=1e-5)


@pytest.mark.parametrize("enabled", [True, False])
def test_select_action_returns_steering_and_exposes_the_steps_diagnostics(steering_dataset, enabled):
    policy = confidently_right(CarilPolicy(config(correction_enabled=enabled)))
    batch = batch_of(steering_dataset)
    action = policy.select_action(batch)
    step = policy.last_step
    assert action.shape == (8, 1)
    assert step.probs.shape == (8, 11) and torch.allclose(step.probs.sum(1), torch.ones(8))
    assert torch.equal(step.action, action)
    again = correct_steering(step.regression, step.probs, policy.bin_edges, generator=torch.Generator().manual_seed(0))
    assert torch.equal(step.correction.case, again.case)
    assert torch.equal(step.correction.steering, again.steering)
    assert (step.correction.case == 2).all()
    chosen = step.correction.steering if enabled else step.regression
    assert torch.allclose(action[:, 0], chosen / STEERING_SCALE)


def test_select_action_refuses_non_finite_images_and_other_shapes(steering_dataset):
    policy, preprocessor, _ = pilotnet_policy()
    image = batch_of(steering_dataset)[IMAGE]
    nan = image.clone()
    nan[0, 0, 0, 0] = float("nan")
    cases = [
        (nan, "holds NaN or infinite values"),
        (torch.full_like(image, float("inf")), "holds NaN or infinite values"),
        (torch.rand(8, 3, 96, 96), r"shape \(B, 3, 64, 64\), got \(8, 3, 96, 96\)"),
        (image[:, :1], r"shape \(B, 3, 64, 64\), got \(8, 1, 64, 64\)"),
        (image[0], r"shape \(B, 3, 64, 64\), got \(3, 64, 64\)"),
    ]
    for images, message in cases:
        with pytest.raises(ValueError, match=f"{IMAGE}: .*{message}"):
            policy.select_action({IMAGE: images})
    # through the pipeline: refused before the normaliser would broadcast one channel to RGB
    for images, message in cases[:2] + cases[3:4]:
        with pytest.raises(ValueError, match=f"{IMAGE}: .*{message}"):
            preprocessor({IMAGE: images})
    assert policy.select_action(preprocessor({IMAGE: image})).shape == (8, 1)


def test_from_pretrained_names_another_policy_type_a_missing_path_and_a_broken_config(tmp_path):
    ACTConfig(device="cpu", push_to_hub=False).save_pretrained(tmp_path / "act")
    with pytest.raises(ValueError, match=r"act is a checkpoint of the 'act' policy, not of 'caril'"):
        CarilPolicy.from_pretrained(tmp_path / "act")
    missing = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    with pytest.raises(FileNotFoundError, match=f"checkpoint {missing} does not exist"):
        CarilPolicy.from_pretrained(missing)
    CarilPolicy(config()).save_pretrained(tmp_path / "broken")
    (tmp_path / "broken" / "config.json").write_text('{"type": "caril",')
    with pytest.raises(BrokenFileError, match=r"broken: config.json is not valid JSON"):
        CarilPolicy.from_pretrained(tmp_path / "broken")


def test_reset_reseeds_the_correction(steering_dataset):
    policy = confidently_right(CarilPolicy(config()))
    batch = batch_of(steering_dataset)
    first = policy.select_action(batch)
    second = policy.select_action(batch)
    policy.reset()
    assert torch.equal(policy.select_action(batch), first)
    assert not torch.equal(first, second)


def test_make_policy_reads_the_steering_units_from_the_dataset(steering_dataset, tmp_path):
    cfg = config(steering_scale=None, input_features={})
    policy = make_policy(cfg, ds_meta=steering_dataset.meta)
    assert policy.config.steering_scale == STEERING_SCALE
    assert policy.config.steering_range_rad == 0.6
    bare = write_steering_dataset(tmp_path / "bare", episodes=2, frames=8, caril_metadata=False)
    low, high = (float(bare.meta.stats["action"][q][0]) for q in ("q01", "q99"))
    policy = make_policy(config(steering_scale=None, input_features={}), ds_meta=bare.meta)
    assert policy.config.steering_scale == steering_scale_from_quantiles(low, high)
    assert policy.config.steering_range_rad is None
    del bare.meta.stats["action"]["q99"]
    with pytest.raises(ValueError, match=r"nor action quantiles.*--policy.steering_scale"):
        make_policy(config(steering_scale=None, input_features={}), ds_meta=bare.meta)


def test_save_and_load_round_trip(steering_dataset, tmp_path):
    policy = CarilPolicy(config(correction_mode="expected"))
    policy.save_pretrained(tmp_path / "policy")
    loaded = CarilPolicy.from_pretrained(tmp_path / "policy")
    batch = batch_of(steering_dataset)
    assert torch.equal(loaded.select_action(batch), policy.select_action(batch))
    assert loaded.config.steering_scale == STEERING_SCALE

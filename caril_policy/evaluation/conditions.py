"""Named test conditions of the closed-loop experiment: env settings applied on top of the test world.

A well-trained model makes the correction a no-op in nominal conditions, so the experiment runs several
(see shared notes "what to expect"): the disturbance adds the same Ornstein-Uhlenbeck steering sequence
per seed in every mode; the shifted worlds change the town or the look of the world.
"""

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Condition:
    name: str
    description: str
    env_overrides: dict = field(default_factory=dict)


CONDITIONS: dict[str, Condition] = {
    condition.name: condition
    for condition in (
        Condition("nominal", "the test town as recorded, no disturbance"),
        Condition(
            "disturbed",
            "OU steering disturbance added to the applied action (theta 0.15, sigma 0.12), same per seed",
            {"disturbance_sigma": 0.12, "disturbance_theta": 0.15},
        ),
        Condition("held_out_town", "town_c: curve radii, lengths and lane width never seen", {"town": "town_c"}),
        Condition(
            "dusk", "the test town in the dusk palette (darker road and grass, dimmer markings)", {"palette": "dusk"}
        ),
    )
}
DEFAULT_CONDITIONS = ("nominal", "disturbed", "held_out_town", "dusk")


def check_conditions(names: list[str]) -> list[Condition]:
    unknown = [name for name in names if name not in CONDITIONS]
    if unknown:
        raise ValueError(f"unknown condition(s) {unknown}; choose from {list(CONDITIONS)}")
    return [CONDITIONS[name] for name in names]

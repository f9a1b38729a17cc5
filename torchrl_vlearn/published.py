"""Published DMC returns to compare learning curves with, at equal frames.

Mean ± standard deviation over seeds of the evaluation return, computed from the raw result
files of SonyResearch/simba (``results/*.csv``; 10–15 seeds). **Frames are simulator steps at
action repeat 2** (100k frames = 50k policy decisions), the recipes' convention, so the points
go on a frames axis as they are. Their SAC is a 256×2 MLP SAC making **2 updates per policy
step**; SAC+SimBa is that SAC with SimBa's residual, layer-normalised network; TD7 has no
published spread.

Examples:
    >>> PUBLISHED["humanoid-stand"]["SAC"][300_000]
    (113, 90)
    >>> sorted(published_points("dog-stand", max_frames=200_000))
    ['SAC', 'SAC+SimBa', 'TD7']
    >>> published_points("dog-stand", max_frames=200_000)["TD7"]
    [(100000, 65, None), (200000, 201, None)]
"""

from __future__ import annotations

__all__ = ["PUBLISHED", "SOURCE", "published_points"]

SOURCE = "SonyResearch/simba raw results, action repeat 2, SAC with 2 updates per step"

# task -> algorithm -> frames -> (mean, std or None)
PUBLISHED: dict[str, dict[str, dict[int, tuple[float, float | None]]]] = {
    "cartpole-swingup": {
        "SAC": {100_000: (853, 9), 200_000: (859, 15), 300_000: (864, 9), 500_000: (863, 10)},
    },
    "cheetah-run": {
        "SAC": {100_000: (329, 43), 200_000: (493, 64), 300_000: (601, 81), 500_000: (716, 108)},
        "SAC+SimBa": {100_000: (559, 43), 200_000: (677, 66), 300_000: (744, 75), 500_000: (815, 69)},
    },
    "walker-walk": {
        "SAC": {100_000: (783, 120), 200_000: (879, 115), 300_000: (913, 80), 500_000: (957, 6)},
    },
    "humanoid-stand": {
        "SAC": {100_000: (6, 0), 200_000: (14, 22), 300_000: (113, 90), 500_000: (201, 154), 1_000_000: (353, 194)},
        "SAC+SimBa": {100_000: (7, 1), 200_000: (25, 42), 300_000: (194, 145), 500_000: (493, 121), 1_000_000: (846, 85)},
    },
    "dog-stand": {
        "SAC": {100_000: (31, 9), 200_000: (69, 48), 300_000: (66, 35), 500_000: (108, 80), 1_000_000: (102, 96)},
        "TD7": {100_000: (65, None), 200_000: (201, None), 300_000: (323, None), 500_000: (607, None), 1_000_000: (753, None)},
        "SAC+SimBa": {100_000: (543, 118), 200_000: (820, 82), 300_000: (890, 70), 500_000: (946, 27), 1_000_000: (960, 17)},
    },
}  # fmt: skip


def published_points(
    task: str, max_frames: int
) -> dict[str, list[tuple[int, float, float | None]]]:
    """``{algorithm: [(frames, mean, std), ...]}`` for ``task`` up to ``max_frames``.

    Empty for a task with no published numbers. The numbers are for action repeat 2: the
    caller checks that its runs use it.
    """
    return {
        algorithm: [
            (f, *point) for f, point in sorted(curve.items()) if f <= max_frames
        ]
        for algorithm, curve in PUBLISHED.get(task, {}).items()
        if min(curve) <= max_frames
    }

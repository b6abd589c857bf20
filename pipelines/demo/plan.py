"""What the demo synthesises and trains: its data plan, its schedule, and the committed
measurement of which model it trains."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from mmflow_data.errors import UserError
from mmflow_data.synth import SynthConfig
from mmflow_data.synth.write import TEST_SCENE, VAL_SCENE

#: The demo's data and training: many short train subjects, since the model study found
#: DiFF's gain over its prior to grow with the number of training pairs, and frames of one
#: subject cost the same as frames of a new one (pipelines/results/study.md); test subjects
#: long enough to score on; epochs that fit about 5 minutes on 2 cores in all.
DEMO_TRAIN_SUBJECTS = 400
DEMO_TRAIN_FRAMES = 5
DEMO_TEST_FRAMES = 30
#: Unseen test subjects (and as many validation subjects).
DEMO_TEST_SUBJECTS = 4
DEMO_EPOCHS = 6
#: Validation pairs scored after every epoch (evenly spaced).
DEMO_VAL_PAIRS = 60
#: The measured choice of the demo's model (``python -m pipelines.demo.choice``), quoted by
#: the report of a demo with the data plan it was measured on.
DEMO_CHOICE = Path(__file__).parents[1] / "results" / "demo_choice.json"
#: The plan fields a candidate of that choice sets; the rest is the data and schedule they share.
CHOICE_FIELDS = ("config", "epochs")
#: What the demo calls each trainable method in its steps and its report.
MODEL_LABELS = {"diff": "DiFF", "diff-t": "DiFF-T", "flot": "FLOT"}
#: Noisy starts behind the prediction plot's spread panel (one pair: a fraction of a second).
PLOT_STARTS = 8


@dataclass(frozen=True)
class DemoPlan:
    """What the demo synthesises and trains: ``train_sequences`` subjects of ``frames``
    frames, ``test_sequences`` unseen subjects of ``test_frames`` frames in each test scene
    (and as many validation subjects in the validation scene, ``VAL_SCENE``, the one
    convention of every recipe: the learning curve, and so how far the demo's training is
    from its plateau, is measured on them), trained for ``epochs`` with the named
    ``config``; ``seed`` seeds the data and the training."""

    train_sequences: int = DEMO_TRAIN_SUBJECTS
    test_scenes: tuple[str, ...] = (TEST_SCENE,)
    test_sequences: int = DEMO_TEST_SUBJECTS
    frames: int = DEMO_TRAIN_FRAMES
    test_frames: int | None = DEMO_TEST_FRAMES
    epochs: int = DEMO_EPOCHS
    config: str = "cpu"
    seed: int = 0

    def __post_init__(self):
        if VAL_SCENE in self.test_scenes:
            raise UserError(f"--test-scenes {','.join(self.test_scenes)}: {VAL_SCENE} holds the validation subjects")

    def synth_config(self) -> SynthConfig:
        return SynthConfig(
            train_sequences=self.train_sequences,
            test_scenes=(*self.test_scenes, VAL_SCENE),
            test_sequences=self.test_sequences,
            frames=self.frames,
            test_frames=self.test_frames,
            seed=self.seed,
        )


PLAN = DemoPlan()


def measured_choice(plan: DemoPlan) -> dict | None:
    """The committed choice of the demo's model (DEMO_CHOICE), where it was measured on
    this plan's data (every field but CHOICE_FIELDS, which the candidates set)."""
    if not DEMO_CHOICE.exists():
        return None
    choice = json.loads(DEMO_CHOICE.read_text())
    shared = {k: v for k, v in json.loads(json.dumps(asdict(plan))).items() if k not in CHOICE_FIELDS}
    same = choice.get("plan") == shared
    return choice if same else None

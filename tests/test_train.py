"""Training end to end on a tiny synthetic capture: the held-out product region must be learned."""
import numpy as np
import pytest

from vitrina.evaluate import psnr
from vitrina.synth import SynthConfig, render_static
from vitrina.train import TrainConfig, Trainer


@pytest.fixture(scope="module")
def trained():
    scene = render_static(SynthConfig(product="box", width=120, height=90, n_views=16, n_test=3, seed=1))
    config = TrainConfig(budget_minutes=5, max_steps=700, rays_per_step=2048,
                         resolution_schedule=((0.0, 48), (0.4, 80)), log_every=10_000)
    trainer = Trainer(scene, config, log=lambda record: None)
    untrained = [trainer.render_frame(i) for i in scene.splits["test"]]
    trainer.fit()
    return scene, trainer, untrained


def test_held_out_product_psnr(trained):
    scene, trainer, untrained = trained
    learned, baseline = [], []
    for i, before in zip(scene.splits["test"], untrained):
        gt, product = scene.load_image(i), scene.load_mask(i) == 2
        learned.append(psnr(trainer.render_frame(i), gt, product))
        baseline.append(psnr(before, gt, product))
    assert trainer.step == 700 and trainer.field.resolution == 80
    assert np.mean(learned) >= 17.0, learned  # 18.2 dB measured; 10.x untrained
    assert np.mean(learned) >= np.mean(baseline) + 3.0, (learned, baseline)  # untrained: 14.7 dB


def test_occupancy_carves_empty_space(trained):
    _, trainer, _ = trained
    assert 0.05 < trainer.occupancy.fraction < 0.9

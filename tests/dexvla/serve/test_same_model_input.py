"""A recorded frame reaches the model as the same pixels through the training loader and through the service:
both decode the view at its recorded size and resize it in one place (the processor)."""

from __future__ import annotations

import torch

from dexvla.data.reader import DexdataReader
from dexvla.data.synthetic import write_synthetic
from dexvla.exp import OFTExp
from dexvla.exp.base import DatasetInfo
from dexvla.policies.runtime import Policy
from dexvla.serve.client import PolicyClient
from dexvla.serve.server import PolicyServer, ServeConfig


def test_a_recorded_frame_gives_the_same_model_input_in_training_and_serving(tmp_path):
    dataset = write_synthetic(tmp_path / "ds", episodes=1, length=6, size=(60, 44), progress=False)  # not 32x32
    exp = OFTExp()
    exp.data.dataset_path, exp.data.num_workers = str(dataset), 0
    t = exp.trainer
    t.output_dir, t.max_steps, t.save_every, t.batch_size, t.device = str(tmp_path / "run"), 1, 1, 2, "cpu"
    t.progress, t.tensorboard = False, False
    exp.model.vlm.image_size, exp.model.horizon = 32, 4
    torch.set_num_threads(1)
    folder = exp.train()

    # the training side: the Exp's own dataset (pipeline + processor), as the loader draws it
    reader = DexdataReader(dataset)
    policy = Policy.from_checkpoint(folder, device="cpu")
    info = DatasetInfo.of(reader, list(policy.cameras.values()))
    train_ds = exp.build_dataset(reader, exp.build_pipeline(exp.norm_stats(reader), info), policy.processor, info)
    ep, frame = reader.locate(3)
    trained = train_ds[3]["pixels"]  # uint8 [V, 32, 32, 3]
    assert trained.shape[1:] == (32, 32, 3)

    # the serving side: the recorded frames at their size, as a robot's client would send them
    seen = []
    batch = policy.batch
    policy.batch = lambda observations: seen.append(batch(observations)) or seen[-1]  # the real batch, recorded
    views = reader.images(ep, frame, list(policy.cameras.values()))
    assert next(iter(views.values())).shape[:2] == (60, 44)
    state = reader.table(ep).state[frame]
    with PolicyServer(policy, ServeConfig(port=0)) as server:
        PolicyClient(server.url).process_frame([views[k] for k in policy.cameras.values()], "x", state)
    served = seen[0]["pixels"][0]
    assert torch.equal(served, trained), float((served.float() - trained.float()).abs().max())

"""Sparsity inside PyTorch Lightning's trainer (issue 29): ``lit.sparsity.lightning_callback``; the
checkpoint Lightning writes prunes to the budget with no output change. (Ultralytics' trainer:
tests/test_ultralytics.py.) Lightning is a test extra, never a LIT dependency."""
import pytest
import torch
import torch.nn.functional as F
from test_sparsity import ResNetLike

import lit
from lit.sparsity.trainers import lightning_callback

from model_zoo import import_vision


def lightning():
    import_vision("torchvision")  # Lightning's torchmetrics imports it; its compiled ops are not built for this torch
    return pytest.importorskip("lightning.pytorch")


@pytest.mark.slow
def test_lightning_training_with_the_callback_leaves_a_checkpoint_that_prunes_exactly(tmp_path):
    pl = lightning()

    class Regressor(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.net = ResNetLike()

        def forward(self, x):
            return self.net(x)

        def training_step(self, batch, batch_idx):
            x, y = batch
            return F.mse_loss(self(x), y)

        def configure_optimizers(self):
            return torch.optim.Adam(self.parameters(), lr=1e-2)

    generator = torch.Generator().manual_seed(0)
    images = torch.randn(64, 3, 8, 8, generator=generator)
    data = torch.utils.data.TensorDataset(images, torch.tanh(images[:, :2] * 2.0))
    torch.manual_seed(0)
    module = Regressor()
    callback = lightning_callback(images[:1], target_macs=0.5)
    trainer = pl.Trainer(max_epochs=6, accumulate_grad_batches=2, callbacks=[callback], default_root_dir=tmp_path,
                         logger=False, enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    trainer.fit(module, torch.utils.data.DataLoader(data, batch_size=8))
    assert callback.sparsity.steps == 6 * 8 // 2  # optimizer steps, not batches
    saved = next((tmp_path / "checkpoints").glob("*.ckpt"))
    assert lit.load(saved, trust_pickle=True).meta["lit_sparsity"]["round_to"] == 1  # for `lit prune` (issue 40)
    fresh = Regressor()
    fresh.load_state_dict(torch.load(saved, weights_only=False)["state_dict"])
    result = lit.prune(fresh.eval(), images[:1], threshold=1e-9, round_to=1)
    assert result.macs_after <= 0.5 * result.macs_before * 1.01
    assert result.max_output_change < 1e-5

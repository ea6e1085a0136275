"""A user's own LightningModule and datamodule, nothing of mta_plugin in them: what `mta-inspect` must handle."""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from torch import nn
from torch.nn import functional as F
from torch.utils.data import DataLoader, TensorDataset

IN_DIM = 4


class TinyUserModule(pl.LightningModule):
    """Encoder, two blocks, a classifier; ``training_step`` logs with ``self.log`` as Lightning modules do."""

    def __init__(self, width: int = 8, num_classes: int = 3, lr: float = 1e-3) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.encoder = nn.Sequential(nn.Linear(IN_DIM, width), nn.ReLU())
        self.blocks = nn.ModuleList(nn.Linear(width, width) for _ in range(2))
        self.classifier = nn.Linear(width, num_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.encoder(x)
        for block in self.blocks:
            h = torch.relu(block(h))
        return self.classifier(h)

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        x, y = batch
        loss = F.cross_entropy(self(x), y)
        self.log("train/loss", loss)
        self.log_dict({"train/acc": torch.tensor(0.5)})
        return loss

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.AdamW(self.parameters(), lr=self.hparams.lr)


class ProbedUserModule(TinyUserModule):
    """The same module with ``mta_probe_forward``: mta-inspect runs it instead of ``training_step``."""

    def mta_probe_forward(self) -> torch.Tensor:
        return self(torch.zeros(2, IN_DIM, device=self.device))


class TinyUserDataModule(pl.LightningDataModule):
    """``num_samples`` random rows, batches of ``batch_size``."""

    def __init__(self, batch_size: int = 5, num_samples: int = 10) -> None:
        super().__init__()
        self.batch_size, self.num_samples = batch_size, num_samples

    def train_dataloader(self) -> DataLoader:
        g = torch.Generator().manual_seed(0)
        data = TensorDataset(torch.randn(self.num_samples, IN_DIM, generator=g),
                             torch.randint(3, (self.num_samples,), generator=g))
        return DataLoader(data, batch_size=self.batch_size)

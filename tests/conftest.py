import os

import pytest
import torch

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

TASK_KINDS = ["mint", "film", "concat", "concat_all", "multihead", "superposition", "independent",
              "mint_hyper"]
ALL_KINDS = [*TASK_KINDS, "goal_mint", "goal_concat", "goal_concat_all", "goal_film"]


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)

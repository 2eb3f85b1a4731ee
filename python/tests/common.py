from resflow_torch.parity import outputs, rel  # noqa: F401
from resflow_torch import load_checkpoint


def read_io(path):
    return load_checkpoint(path)

import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

os.environ.setdefault("DGLBACKEND", "pytorch")
ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(autouse=True)
def _restore_process_settings():
    """Scripts' main() sets process-wide things: one-line warnings (matching.cli), SIGTERM as
    Ctrl-C (train.py); a test that calls one in-process leaves the next test Python's own."""
    import signal
    import warnings
    format_warning = warnings.formatwarning
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    warnings.formatwarning = format_warning
    for s, handler in handlers.items():
        signal.signal(s, handler)


@pytest.fixture
def python_sigint():
    """Python's own Ctrl-C handler for a test that sends itself a SIGINT, also where the tests
    were started with SIGINT ignored (a script's ``cmd &``: the handlers under test keep an
    ignored signal ignored, so the SIGINT would never arrive); the fixture above restores what
    was there."""
    import signal
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def photo_bgr() -> np.ndarray:
    """scikit-image's astronaut photograph (512x512), BGR uint8."""
    from skimage import data
    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)


@pytest.fixture(scope="session")
def warped_pair(photo_bgr):
    """(image0, image1, H): the photo and its warp by a known homography."""
    H = np.array([[0.95, -0.20, 60.0], [0.18, 0.93, -20.0], [1e-4, -5e-5, 1.0]])
    h, w = photo_bgr.shape[:2]
    return photo_bgr, cv2.warpPerspective(photo_bgr, H, (w, h)), H


@pytest.fixture(scope="session")
def random_carhynet_dir(tmp_path_factory):
    """A random CAR-HyNet weight file (seed 0) in its own folder: the matcher's frozen front
    end in training tests, and a --weights folder for the CLI tests."""
    import torch
    from models.carhynet import CARHyNet
    from models.weights import save_carhynet
    folder = tmp_path_factory.mktemp("carhynet")
    torch.manual_seed(0)
    save_carhynet(CARHyNet(), folder / "car_hynet.pt")
    return folder


@pytest.fixture
def one_torch_thread():
    """Small tensors on a shared 2-core box: one intra-op thread avoids OpenMP oversubscription."""
    import torch
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)

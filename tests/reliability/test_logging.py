"""A TensorBoard directory that breaks, and a pickle payload where weights should be."""

from __future__ import annotations

import shutil
import time

import pytest

from hybrid.errors import HybridError
from hybrid.training.tensorboard import TensorBoardLog
from tests.runs import TINY

# tensorboard's own writer thread dies with the deleted directory, whichever test is running then
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")


@pytest.mark.reliability(30)
def test_a_tensorboard_path_that_is_a_file_is_refused_at_start(tmp_path) -> None:
    path = tmp_path / "tensorboard"
    path.write_text("not a directory")
    with pytest.raises(HybridError, match="is a file"):
        TensorBoardLog(tmp_path, TINY)


@pytest.mark.reliability(30)
@pytest.mark.filterwarnings(
    "ignore::pytest.PytestUnhandledThreadExceptionWarning"
)  # tensorboard's own thread
def test_a_deleted_tensorboard_directory_is_reported_once_and_never_stops_training(tmp_path, capsys) -> None:
    log = TensorBoardLog(tmp_path, TINY)
    log({"rollout/return_mean": 0.0}, 0)  # the writer is made at the first metrics
    assert log.writer is not None
    log.writer.flush()  # the writer thread has created its file: rmtree does not race with it
    shutil.rmtree(tmp_path / "tensorboard")
    for step in range(50):
        log({"rollout/return_mean": -1.0 * step}, step)  # must not raise
        if log.failed:
            break
        time.sleep(0.02)  # the writer thread fails asynchronously
    log.close()
    assert log.failed
    assert capsys.readouterr().err.count("TensorBoard logging stopped") == 1

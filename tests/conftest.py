import pytest

from coco_rl.data import MiniSSMB, make_mini_ssmb


@pytest.fixture(scope="session")
def ssmb_root(tmp_path_factory):
    """A small Mini-SSMB shared by the tests (seconds to generate)."""
    return make_mini_ssmb(tmp_path_factory.mktemp("ssmb") / "data", n_train=800, n_test=400, seed=0,
                         n_val=200, progress=False)


@pytest.fixture(scope="session")
def ssmb_test(ssmb_root):
    return MiniSSMB(ssmb_root, "test")


@pytest.fixture(scope="session")
def ssmb_train(ssmb_root):
    return MiniSSMB(ssmb_root, "train")


@pytest.fixture(scope="session")
def ssmb_val(ssmb_root):
    return MiniSSMB(ssmb_root, "val")

"""Serving a registered model over REST with MLflow's own scoring server (issue 33 item 1):
`mlflow models serve -m models:/... --env-manager local` answers `POST /invocations` with the
actions the same version gives in process, step by step over whole episodes, for a discrete
(FrozenLake, ours) and a continuous (Tailgate, the paper's D2T2) policy; a bad request is a 4xx
whose message is one line, never a 500 nor a Python traceback (docs/deploy.md, "Serving a
registered model over REST")."""

from __future__ import annotations

import json
import shutil
import urllib.error
import urllib.request
from types import SimpleNamespace

import mlflow
import numpy as np
import pytest
from mlflow.exceptions import MlflowException

from d2t2 import tracking
from d2t2.envs.make import make_env_fn
from d2t2.pipeline import run_pipeline
from tests.mlflow_server import start_model_server

#: One worker runs them all (pyproject's ``--dist loadgroup``): each server starts once.
pytestmark = pytest.mark.xdist_group("rest-serving")

FROZENLAKE = "frozenlake-d2t2-steer-n"  # the quick start's default: ours, discrete actions
EPISODES = 20  # issue 33: every step of 20 whole episodes per task


def use_store(tracking_uri: str) -> None:
    # `models:/` URIs resolve through MLflow's global registry URI, which wins over
    # MLFLOW_TRACKING_URI once anything (a d2t2 session, another test) has set it
    mlflow.set_tracking_uri(tracking_uri)
    mlflow.set_registry_uri(tracking_uri)


@pytest.fixture(scope="module")
def frozenlake_model(tmp_path_factory, mlflow_template_db):
    """A smoke FrozenLake policy of ours registered in a store of its own, aliased
    ``champion``: served as ``models:/NAME@ALIAS``."""
    root = tmp_path_factory.mktemp("frozenlake-model")
    shutil.copyfile(mlflow_template_db, root / "mlflow.db")
    tracking_uri = f"sqlite:///{root / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
        mp.setenv("D2T2_HOME", str(root / "d2t2"))
        mp.setenv("MLFLOW_TRACKING_URI", tracking_uri)
        result = run_pipeline(FROZENLAKE, smoke=True, progress=False)
        registered = result.tracking.registered
        tracking.promote(registered.name, registered.version, "champion")
    return SimpleNamespace(
        uri=f"models:/{registered.name}@champion", tracking_uri=tracking_uri, result=result
    )


@pytest.fixture(scope="module")
def tailgate_model(trained_pipeline):
    """The session's smoke ``tailgate-d2t2`` (continuous actions), served as
    ``models:/NAME/VERSION``."""
    registered = trained_pipeline.result.tracking.registered
    return SimpleNamespace(
        uri=registered.uri,
        tracking_uri=trained_pipeline.env["MLFLOW_TRACKING_URI"],
        result=trained_pipeline.result,
    )


def serve(model, root):
    """The scoring server of ``model`` and the same version loaded in this process."""
    server = start_model_server(root, model.uri, model.tracking_uri)
    try:
        use_store(model.tracking_uri)
        local = mlflow.pyfunc.load_model(model.uri)
    except BaseException:
        server.stop()
        raise
    manifest = json.loads((model.result.bundle_path / "manifest.json").read_text())
    return SimpleNamespace(url=server.url, server=server, local=local, manifest=manifest)


@pytest.fixture(scope="module")
def frozenlake_served(frozenlake_model, tmp_path_factory):
    served = serve(frozenlake_model, tmp_path_factory.mktemp("serve-frozenlake"))
    yield served
    served.server.stop()


@pytest.fixture(scope="module")
def tailgate_served(tailgate_model, tmp_path_factory):
    served = serve(tailgate_model, tmp_path_factory.mktemp("serve-tailgate"))
    yield served
    served.server.stop()


# --- requests ------------------------------------------------------------------------------


def post(url: str, body: bytes | str, content_type: str = "application/json"):
    """(status, body text) of ``POST url/invocations``."""
    data = body.encode() if isinstance(body, str) else body
    request = urllib.request.Request(
        url + "/invocations", data=data, headers={"Content-Type": content_type}
    )
    try:
        with urllib.request.urlopen(request, timeout=120) as response:
            return response.status, response.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode()


def split(histories: list[dict]) -> dict:
    """MLflow's ``dataframe_split``: one row per history."""
    columns = ["observations", "actions", "rewards"]
    return {
        "dataframe_split": {
            "columns": columns,
            "data": [[h[c] for c in columns] for h in histories],
        }
    }


def predictions(url: str, payload: dict) -> np.ndarray:
    status, text = post(url, json.dumps(payload))
    assert status == 200, text
    return np.asarray(json.loads(text)["predictions"])


# --- whole episodes ------------------------------------------------------------------------


def env_action(space, action):
    """The served action as the env takes it: the policy's tanh output mapped onto the Box's
    bounds, as the evaluation does (identity on Tailgate's [-1, 1])."""
    if hasattr(space, "n"):
        return int(action)
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    return (low + (np.asarray(action, np.float64) + 1.0) * (high - low) / 2.0).astype(space.dtype)


def play_over_rest(served, episodes: int = EPISODES, seed: int = 0):
    """``episodes`` episodes of the env the bundle records, played in lockstep on this side:
    each step the growing history of every unfinished episode goes to the server in one
    request, and its answer must be what the version gives in process on the same histories.
    Returns the episodes' lengths."""
    env = served.manifest["env"]
    make = make_env_fn(env["id"], env.get("kwargs", {}), env.get("max_episode_steps"))
    envs = [make() for _ in range(episodes)]
    histories = []
    for i, e in enumerate(envs):
        obs, _ = e.reset(seed=seed + i)
        histories.append({"observations": [flat(obs)], "actions": [], "rewards": []})
    running = list(range(episodes))
    while running:
        batch = [histories[i] for i in running]
        served_actions = predictions(served.url, split(batch))
        local_actions = served.local.predict(batch)
        assert served_actions.shape == local_actions.shape == (len(batch), *local_actions.shape[1:])
        if np.issubdtype(local_actions.dtype, np.integer):
            np.testing.assert_array_equal(served_actions, local_actions)
        else:
            np.testing.assert_allclose(served_actions, local_actions, rtol=1e-5, atol=1e-6)
        for i, action in zip(list(running), served_actions.tolist(), strict=True):
            obs, reward, terminated, truncated, _ = envs[i].step(
                env_action(envs[i].action_space, action)
            )
            histories[i]["actions"].append(action)
            histories[i]["rewards"].append(float(reward))
            if terminated or truncated:
                running.remove(i)
            else:
                histories[i]["observations"].append(flat(obs))
    return [len(h["actions"]) for h in histories]


def flat(obs) -> list[float]:
    return np.asarray(obs, dtype=np.float32).reshape(-1).tolist()


@pytest.mark.parametrize("task", ["frozenlake", "tailgate"])
def test_served_actions_equal_the_version_in_process_over_whole_episodes(task, request):
    served = request.getfixturevalue(f"{task}_served")
    lengths = play_over_rest(served)
    limit = {"frozenlake": 100, "tailgate": 40}[task]  # the envs' time limits
    assert all(1 <= n <= limit for n in lengths), lengths


def test_the_same_batch_in_each_json_form_gets_the_same_answer(frozenlake_served):
    url = frozenlake_served.url
    start = [1.0] + [0.0] * 15
    nxt = [0.0, 0.0, 0.0, 0.0, 1.0] + [0.0] * 11
    batch = [
        {"observations": [start]},  # t = 0: actions and rewards left out
        {"observations": [start, nxt], "actions": [1], "rewards": [0.0]},
    ]
    expected = frozenlake_served.local.predict(batch)
    full = [{"actions": [], "rewards": [], **h} for h in batch]
    for payload in (split(full), {"dataframe_records": batch}, {"inputs": batch}):
        np.testing.assert_array_equal(predictions(url, payload), expected)
    # `inputs` holding one dict is one history
    one = predictions(url, {"inputs": batch[1]})
    np.testing.assert_array_equal(one, expected[1:])


# --- bad requests --------------------------------------------------------------------------

OBS = [1.0] + [0.0] * 15  # FrozenLake's start state, one-hot


def history(**changes) -> dict:
    return {"observations": [OBS, OBS], "actions": [0], "rewards": [0.0], **changes}


#: name -> (request body, what the one-line message says); each is refused by d2t2's parser
REFUSED_BY_D2T2 = {
    "one observation of another width": (
        split([history(observations=[OBS, OBS[:3]])]),
        "equal length",
    ),
    "observations of another width": (
        split([history(observations=[OBS[:3], OBS[:3]])]),
        "observations must be (t+1, 16)",
    ),
    "no observations": (
        {"dataframe_records": [{"actions": [], "rewards": []}]},
        "no observations",
    ),
    "actions missing at t = 1": (
        {"dataframe_records": [{"observations": [OBS, OBS], "rewards": [0.0]}]},
        "actions must have shape (1,)",
    ),
    "NaN observation": (
        split([history(observations=[OBS, [float("nan")] * 16])]),
        "observations must be finite",
    ),
    "NaN reward": (split([history(rewards=[float("nan")])]), "rewards must be finite"),
    "action outside the action space": (split([history(actions=[7])]), "integers in [0, 4)"),
    "fractional action": (split([history(actions=[1.5])]), "integers in [0, 4)"),
    "one action too many": (split([history(actions=[0, 1])]), "actions must have shape (1,)"),
    "a history not from step 0 (timesteps)": (
        {"dataframe_records": [{**history(), "timesteps": [5, 6]}]},
        "unknown key timesteps",
    ),
    "unknown column": (
        {"dataframe_split": {"columns": ["observations", "return"], "data": [[[OBS], 1.0]]}},
        "unknown key return",
    ),
    "strings": (split([history(observations="abc")]), "must be numbers"),
    "no histories": (
        {"dataframe_split": {"columns": ["observations"], "data": []}},
        "no histories",
    ),
    "not a history": ({"inputs": 3}, "the input must be histories"),
}


def assert_refused(status: int, text: str) -> str:
    """A 4xx whose JSON body carries MLflow's error fields and no traceback; its message."""
    assert 400 <= status < 500, (status, text)
    assert "Traceback" not in text and "stack_trace" not in text, text
    body = json.loads(text)
    assert body["error_code"] in ("INVALID_PARAMETER_VALUE", "BAD_REQUEST"), body
    return body["message"]


def test_bad_requests_are_a_4xx_with_one_line_and_no_traceback(frozenlake_served):
    url = frozenlake_served.url
    for name, (payload, says) in REFUSED_BY_D2T2.items():
        # NaN is not JSON, but Python's json (and MLflow's server) read it: a client may send it
        status, text = post(url, json.dumps(payload))
        message = assert_refused(status, text)
        assert status == 400, (name, status, text)
        assert says in message and "\n" not in message and len(message) < 200, (name, message)
    # MLflow's own refusals, before d2t2 sees anything: a 400 without a traceback, in MLflow's
    # words (malformed JSON: a line that says so, then the request's text echoed back)
    status, text = post(url, '{"dataframe_split": {"columns": ["observations"], "data": [[')
    assert "valid JSON" in assert_refused(status, text).splitlines()[0]
    status, text = post(url, json.dumps({"histories": [history()]}))
    assert "exactly one of the input fields" in assert_refused(status, text)
    status, _ = post(url, "observations", content_type="text/plain")
    assert status == 415
    # the server still answers after all of it
    assert predictions(url, split([history()])).shape == (1,)
    # in process the same refusal is MLflow's exception type, with the same line
    with pytest.raises(MlflowException, match=r"^history 0: unknown key timesteps; [^\n]*$"):
        frozenlake_served.local.predict([{**history(), "timesteps": [5, 6]}])


def test_bad_continuous_actions_are_a_400_in_one_line(tailgate_served):
    obs = [0.0, 10.0, 15.0, 9.0]
    cases = {
        "action width": (
            {"observations": [obs, obs], "actions": [[0.1, 0.2]], "rewards": [0.0]},
            "actions must have shape (1, 1)",
        ),
        "NaN action": (
            {"observations": [obs, obs], "actions": [[float("nan")]], "rewards": [0.0]},
            "actions must be finite",
        ),
        "observation width": ({"observations": [obs[:3]]}, "observations must be (t+1, 4)"),
    }
    for name, (bad, says) in cases.items():
        status, text = post(tailgate_served.url, json.dumps({"dataframe_records": [bad]}))
        message = assert_refused(status, text)
        assert status == 400 and says in message and "\n" not in message, (name, message)

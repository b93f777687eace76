"""The policy server and its client on loopback: the remote policy equals the local one, bad
messages get named errors, and a garbage client does not disturb another one being served."""
import re
import threading

import msgpack
import numpy as np
import pytest
import torch

from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.runtime import PolicyClient, PolicyServer, RealtimeExecutor, RuntimeConfig, ServerError, SimRobot, wire
from retouch_rl.schema import HISTORY, TACTILE_FRAME, VIEWS

MAX_BYTES = 400_000  # a 32 px observation is about 80 kB


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return ReTouchPolicy(PolicyConfig.preset("tiny")).eval()


@pytest.fixture(scope="module")
def server(tiny):
    with PolicyServer(tiny, max_message_bytes=MAX_BYTES) as srv:
        yield srv


def obs(**change):
    g = torch.Generator().manual_seed(0)
    o = {"proprio": torch.zeros(18), "tactile_window": torch.rand(HISTORY, *TACTILE_FRAME, generator=g),
         "images": {v: torch.randint(0, 255, (32, 32, 3), dtype=torch.uint8, generator=g) for v in VIEWS},
         "task_id": 4, "instruction": "Press the button"}
    o.update(change)
    return o


def commands(policy, ticks=20):
    robot = SimRobot("ButtonPress", image_size=32, seed=1, realtime=False)
    out = []
    executor = RealtimeExecutor(policy, robot, RuntimeConfig("blocking", latency=LatencyConfig.preset("paper"), seed=1),
                                on_tick=lambda k, a: out.append(a.clone()))
    try:
        executor.run(ticks)
    finally:
        robot.close()
    return torch.stack(out)


def test_remote_policy_sends_the_same_commands_as_the_local_one(tiny, server):
    with PolicyClient(server.url) as client:
        assert client.metadata["latents_shape"] == [tiny.num_slots, tiny.cfg.expert_dim]
        remote = commands(client)
    assert torch.equal(remote, commands(tiny))


def test_arrays_round_trip_with_dtype_and_shape():
    arrays = {"f": np.arange(6, dtype=np.float32).reshape(2, 3), "u": np.zeros((2, 1, 3), np.uint8),
              "i": np.array(7, np.int64), "b": np.array([True, False])}
    back = wire.unpack(wire.pack({"a": arrays, "t": torch.ones(2)}))
    for k, v in arrays.items():
        assert back["a"][k].dtype == v.dtype and back["a"][k].shape == v.shape and np.array_equal(back["a"][k], v)
    header = msgpack.ExtType(wire.ARRAY_EXT, msgpack.packb(["float32", [4], b"\0" * 15]))
    with pytest.raises(wire.WireError, match=r"float32 \(4,\) needs 16 bytes, got 15"):
        wire.unpack(msgpack.packb({"x": header}))


@pytest.mark.parametrize("message, field, text", [
    (b"\x93not msgpack", "message", "not valid msgpack"),
    ("a text frame", "message", "text frame"),
    (wire.pack([1, 2]), "message", "expected a msgpack map"),
    (wire.pack({"type": "full_pass", "obs": obs(proprio=torch.zeros(17))}), "proprio",
     r"expected shape \(18\), got \(17\)"),
    (wire.pack({"type": "full_pass", "obs": {k: v for k, v in obs().items() if k != "tactile_window"}}),
     "tactile_window", r"missing, expected a float32 array of shape \(10, 5, 120, 3\)"),
    (wire.pack({"type": "full_pass", "obs": obs(tactile_window=torch.full((HISTORY, *TACTILE_FRAME), float("nan")))}),
     "tactile_window", "18000 non-finite values"),
    (wire.pack({"type": "full_pass", "obs": obs(images={v: torch.zeros(32, 32, 3) for v in VIEWS})}),
     "images.wrist", "expected dtype torch.uint8"),
    (wire.pack({"type": "full_pass", "obs": obs(), "noise": torch.zeros(16, 17)}), "noise",
     r"expected shape \(16, 18\)"),
    (wire.pack({"type": "refine", "obs": obs(), "offset": 4}), "type", "refine before any full_pass"),
    (wire.pack({"type": "forward"}), "type", "expected full_pass, refine or reset"),
    (b"\x00" * (MAX_BYTES + 1), "message", f"{MAX_BYTES + 1} bytes exceeds max_message_bytes={MAX_BYTES}"),
])
def test_a_bad_message_gets_an_error_naming_the_field_and_the_connection_stays_open(server, message, field, text):
    with PolicyClient(server.url) as client:
        reply = client.send_bytes(message)
        assert reply["type"] == "error" and reply["field"] == field, reply
        assert re.search(text, reply["error"]), reply["error"]
        assert client.request({"type": "full_pass", "obs": obs()})["chunk"].shape == (16, 18)  # still served


def test_server_keeps_serving_one_client_while_another_sends_garbage(server):
    served, errors = [], []

    def good():
        with PolicyClient(server.url) as client:
            for _ in range(3):
                first = client.request({"type": "full_pass", "obs": obs()})
                for offset in (4, 8, 12):
                    served.append(client.request({"type": "refine", "obs": obs(), "offset": offset,
                                                  "chunk_id": first["chunk_id"], "latents": first["latents"]}))

    thread = threading.Thread(target=good)
    thread.start()
    rng = np.random.default_rng(0)
    with PolicyClient(server.url) as bad:
        while thread.is_alive() or len(errors) < 5:
            noise = rng.integers(0, 256, int(rng.integers(0, 2000)), dtype=np.uint8).tobytes()
            reply = bad.send_bytes(b"\xc1" + noise)  # 0xc1 is never valid msgpack: garbage, whatever follows
            errors.append(reply)
            bad.request({"type": "full_pass", "obs": obs()})  # its own session's chunk ids start at 1
            with pytest.raises(ServerError, match="chunk_id: refine of chunk 0, but this connection's context"):
                bad.request({"type": "refine", "obs": obs(), "offset": 4, "chunk_id": 0,
                             "latents": np.zeros((20, 32), np.float32)})
    thread.join()
    assert len(served) == 9 and all(r["type"] == "result" and r["chunk"].shape == (16, 18) for r in served)
    assert errors and all(r["type"] == "error" and r["field"] == "message" for r in errors)


def test_a_frame_over_twice_the_limit_closes_only_its_connection(server):
    from websockets.exceptions import ConnectionClosed

    with PolicyClient(server.url) as bad, PolicyClient(server.url) as good:
        with pytest.raises(ConnectionClosed):
            bad.send_bytes(b"\x00" * (3 * MAX_BYTES))
        assert good.request({"type": "full_pass", "obs": obs()})["type"] == "result"

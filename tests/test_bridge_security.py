"""The shipped production Zenoh profile (TLS, user/password, access control) on loopback.

Test-only certificates are generated here with the openssl CLI (no private key
is shipped). A session without the credentials can neither receive poses nor
inject any; an authenticated consumer receives them but cannot put on mocap/**.
"""

from __future__ import annotations

import shutil
import subprocess
import time

import pytest
import zenoh

from mocap import wire
from mocap.bridge import Bridge
from mocap.pose_source import PoseSource
from mocap.zenoh_config import load_config
from sim.motive import SimulatedMotive
from test_mocap_helpers import free_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")

ADDR = "127.0.0.13"
MOTIVE_ADDR = "127.0.0.10"


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-days", "1", "-subj", "/CN=tello-npe test CA", "-keyout", "ca.key",
             "-out", "ca.pem", cwd=d)
    _openssl("req", *ec, "-subj", "/CN=mocap-bridge", "-keyout", "bridge.key", "-out", "bridge.csr", cwd=d)
    (d / "ext.cnf").write_text(f"subjectAltName=IP:{ADDR},DNS:localhost\nbasicConstraints=CA:FALSE\n"
                               "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", "bridge.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "1", "-extfile", "ext.cnf", "-out", "bridge.pem", cwd=d)
    (d / "users.txt").write_text("mocap-bridge:bridge-test-pw\nflight:flight-test-pw\n")
    return d


def bridge_config(pki, endpoint):
    return load_config("production-bridge", listen=[endpoint], overrides={
        "transport/link/tls/root_ca_certificate": str(pki / "ca.pem"),
        "transport/link/tls/listen_certificate": str(pki / "bridge.pem"),
        "transport/link/tls/listen_private_key": str(pki / "bridge.key"),
        "transport/auth/usrpwd/password": "bridge-test-pw",
        "transport/auth/usrpwd/dictionary_file": str(pki / "users.txt"),
    })


def client_config(pki, endpoint, user=None, password=None):
    overrides = {"transport/link/tls/root_ca_certificate": str(pki / "ca.pem")}
    cfg = load_config("production-client", connect=[endpoint], overrides=overrides)
    if user is None:
        cfg.insert_json5("transport/auth/usrpwd", '{"user": null, "password": null}')
    else:
        cfg.insert_json5("transport/auth/usrpwd/user", f'"{user}"')
        cfg.insert_json5("transport/auth/usrpwd/password", f'"{password}"')
    return cfg


def try_open(cfg):
    try:
        return zenoh.open(cfg)
    except Exception:          # zenoh.ZError: no link could be opened
        return None


def test_production_profile_on_loopback(pki):
    endpoint = f"tls/{ADDR}:{free_port(ADDR)}"
    poses = {"tello1": ((1.0, 2.0, 1.0), (0.0, 0.0, 0.0, 1.0))}
    with SimulatedMotive(lambda: poses, address=MOTIVE_ADDR, rate_hz=120) as motive, \
            Bridge(MOTIVE_ADDR, command_port=motive.command_address[1], local_address=ADDR, data_port=0,
                   zenoh_config=bridge_config(pki, endpoint)) as bridge:
        # the consumer with credentials gets poses over TLS
        source = PoseSource(client_config(pki, endpoint, "flight", "flight-test-pw"))
        opened = []
        try:
            pose = source.wait_for("tello1", 5.0)
            assert pose is not None and pose.position == pytest.approx((1.0, 2.0, 1.0))

            # no credentials or a wrong password: the client cannot open a session at all
            assert try_open(client_config(pki, endpoint)) is None
            assert try_open(client_config(pki, endpoint, "flight", "not-the-password")) is None
            # plain TCP to the TLS port (peer mode opens a session, but gets no link)
            plain = zenoh.open(load_config("loopback", listen=[], connect=[endpoint.replace("tls/", "tcp/")]))
            opened.append(plain)
            heard = []
            plain.declare_subscriber("mocap/**", lambda smp: heard.append(smp))
            plain.put(wire.pose_key("tello1"), b"forged")

            # an authenticated consumer may not put on mocap/** either
            forged = wire.encode_pose(wire.Pose("tello1", 99, 1 << 30, 0, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0)))
            intruder = zenoh.open(client_config(pki, endpoint, "flight", "flight-test-pw"))
            opened.append(intruder)
            seen_ids = []
            intruder_heard = []
            intruder.declare_subscriber(wire.ALL_POSES, lambda smp: intruder_heard.append(smp))
            watcher = source._session.declare_subscriber(
                wire.ALL_POSES, lambda smp: seen_ids.append(wire.decode_pose(smp.payload.to_bytes()).id))
            time.sleep(0.3)
            for _ in range(20):
                intruder.put(wire.pose_key("tello1"), forged)
                intruder.put(wire.STATUS_KEY, b"{}")
                time.sleep(0.01)
            time.sleep(0.5)
            assert intruder_heard, "an authenticated consumer receives the poses"
            assert seen_ids and 99 not in seen_ids, "the forged pose must not reach anyone"
            assert source.latest("tello1").id != 99
            assert source.rejected == 0
            # ...while a session that logs in as the bridge may (a bridge behind a separate router)
            relay = zenoh.open(client_config(pki, endpoint, "mocap-bridge", "bridge-test-pw"))
            opened.append(relay)
            relayed = wire.encode_pose(wire.Pose("relay1", 77, 5, 0, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 1.0)))
            time.sleep(0.2)
            for _ in range(10):
                relay.put(wire.pose_key("relay1"), relayed)
                time.sleep(0.01)
            assert source.wait_for("relay1", 2.0) is not None and 77 in seen_ids
            watcher.undeclare()
            # it hears its own put (local delivery) and nothing from the bridge
            assert [smp.payload.to_bytes() for smp in heard] == [b"forged"]
            assert not plain.info.peers_zid() and not plain.info.routers_zid()
        finally:
            for s in opened:
                s.close()
            source.close()
        assert bridge.client.stats.malformed == 0


def test_shipped_configs_are_safe_by_default():
    """The shipped files parse, and say what the issue asks: peer mode on loopback
    with no scouting; production over TLS only, with auth and default-deny ACL."""
    import json

    lb = load_config("loopback")
    assert json.loads(lb.get_json("mode")) == "peer"
    assert json.loads(lb.get_json("scouting/multicast/enabled")) is False
    assert json.loads(lb.get_json("scouting/gossip/enabled")) is False
    for ep in json.loads(lb.get_json("listen/endpoints")) + json.loads(lb.get_json("connect/endpoints")):
        assert ep.startswith("tcp/127.0.0.1:")
    for name in ("production-bridge", "production-client"):
        cfg = load_config(name)
        assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
        assert json.loads(cfg.get_json("transport/auth/usrpwd/user"))
    acl = json.loads(load_config("production-bridge").get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    put_rules = {r["id"] for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]}
    put_subjects = {s for p in acl["policies"] if set(p["rules"]) & put_rules for s in p["subjects"]}
    users = {s["id"]: s.get("usernames", []) for s in acl["subjects"]}
    assert [u for s in put_subjects for u in users[s]] == ["mocap-bridge"]


def test_local_profiles_are_safe_by_default(tmp_path, monkeypatch):
    """The one-machine profiles: the flight side connects only; the bridge listens on loopback only, refuses to
    start on a taken port, and lets logged-in sessions subscribe but put nothing; both log in with the per-user
    credentials file (and only they do: the production profiles keep their own settings)."""
    import json

    from mocap.credentials import ENV, load_or_create
    from mocap.zenoh_config import bridge_spec

    monkeypatch.setenv(ENV, str(tmp_path / "zenoh-credentials"))
    creds = load_or_create()
    flight = load_config("loopback")
    assert json.loads(flight.get_json("listen/endpoints")) == []
    bridge = load_config(bridge_spec("loopback"))
    assert bridge_spec(None) == bridge_spec("loopback") == "loopback-bridge"
    assert bridge_spec("production-bridge") == "production-bridge"
    for cfg in (flight, bridge):
        assert json.loads(cfg.get_json("mode")) == "peer"
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
        assert json.loads(cfg.get_json("transport/link/protocols")) == ["tcp"]
        for ep in json.loads(cfg.get_json("listen/endpoints")) + json.loads(cfg.get_json("connect/endpoints")):
            assert ep.startswith("tcp/127.0.0.1:")
        auth = json.loads(cfg.get_json("transport/auth/usrpwd"))
        assert auth["user"] == creds.user and auth["password"] == creds.password
        assert auth["dictionary_file"] == str(creds.path)
    assert json.loads(bridge.get_json("listen/exit_on_failure")) is True
    acl = json.loads(bridge.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert not [r for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]]
    for name in ("production-bridge", "production-client"):
        assert json.loads(load_config(name).get_json("transport/auth/usrpwd/password")) == "CHANGE-ME"

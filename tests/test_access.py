"""A router with user/password authentication and access control (shared.access): only the commander may put on
the command keys; a stranger with other credentials is dropped at the router, a wrong password never gets in, and
the drone ignores what is not signed with its key anyway."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Iterator

import pytest
from pydantic import ValidationError
from waiting import wait_until

from services.launcher import free_port
from shared import auth, keys
from shared.access import AccessError, access_control
from shared.bus import Bus, BusError, QoS, StoppedWhileConnecting, run_router
from shared.codec import encode
from shared.config import BusSettings, TlsSettings
from shared.keys import Service, Topic
from shared.messages import Action, Command, Health, now_ns

PASSWORDS = {"commander": "c-secret", "agent": "a-secret", "stranger": "s-secret"}
ROLES = {"commander": ["commander"], "agent": ["drone-agent"], "stranger": ["observer"]}


@pytest.fixture()
def secured(tmp_path) -> Iterator[tuple[str, dict[str, BusSettings]]]:
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{user}:{password}\n" for user, password in PASSWORDS.items()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    router = threading.Thread(target=run_router, args=([endpoint], stop),
                              kwargs={"like": BusSettings(users_file=str(users), roles=ROLES)}, daemon=True)
    router.start()
    time.sleep(0.5)
    key = tmp_path / "sky1.key"
    auth.write_key(key, auth.new_key())
    clients = {}
    for user, password in PASSWORDS.items():
        (tmp_path / f"{user}.password").write_text(password + "\n")
        clients[user] = BusSettings(connect=[endpoint], user=user, password_file=str(tmp_path / f"{user}.password"),
                                    key_file=str(key))
    try:
        yield endpoint, clients
    finally:
        stop.set()
        router.join(5)


def command(name: str) -> Command:
    t = now_ns()
    return Command(stamp_ns=t, action=Action.HOVER, name=name, publish_ns=t)


def test_only_the_commanders_user_may_put_commands_and_a_strangers_never_reach_the_drone(secured):
    _, clients = secured
    agent = Bus(clients["agent"], "sky1", Service.DRONE_AGENT, "agent-1", give_up_after_s=5)
    commander = Bus(clients["commander"], "sky1", Service.COMMANDER, "commander-1", give_up_after_s=5)
    stranger = Bus(clients["stranger"], "sky1", Service.RECORDER, "stranger", give_up_after_s=5)
    got: list[Command] = []
    try:
        agent.subscribe(Topic.COMMAND, Command, got.append)
        time.sleep(0.3)
        stranger.publisher(Topic.COMMAND, QoS.COMMAND).put(command("from-stranger"))  # signed with the right key
        commander.publisher(Topic.COMMAND, QoS.COMMAND).put(command("from-commander"))
        assert wait_until(lambda: len(got) == 1, 3.0)
        time.sleep(0.5)
        assert [c.name for c in got] == ["from-commander"]
        assert agent.drops.total == 0  # dropped at the router: it never reached the drone
    finally:
        for bus in (agent, commander, stranger):
            bus.close()


def test_a_wrong_password_never_gets_in_and_a_missing_one_is_a_clear_error(secured, tmp_path, monkeypatch):
    _, clients = secured
    wrong = tmp_path / "wrong.password"
    wrong.write_text("guess\n")
    with pytest.raises((StoppedWhileConnecting, BusError)):
        Bus(clients["commander"].model_copy(update={"password_file": str(wrong)}), "sky1", Service.COMMANDER,
            "commander-2", give_up_after_s=2)
    monkeypatch.delenv("SKYHAND_ZENOH_PASSWORD", raising=False)
    with pytest.raises(BusError, match="needs a password"):
        Bus(clients["commander"].model_copy(update={"password_file": None}), "sky1", Service.COMMANDER,
            "commander-3", give_up_after_s=2)


def test_each_role_puts_only_its_own_health_and_an_observer_reads_it(secured):
    _, clients = secured
    fast = {user: settings.model_copy(update={"health_period_s": 0.1}) for user, settings in clients.items()}
    agent = Bus(fast["agent"], "sky1", Service.DRONE_AGENT, "agent-1", give_up_after_s=5)
    commander = Bus(fast["commander"], "sky1", Service.COMMANDER, "commander-1", give_up_after_s=5)
    impostor = Bus(fast["stranger"], "sky1", Service.VISION_WORKER, "impostor", give_up_after_s=5)  # an observer
    observer = Bus(clients["stranger"], "sky1", Service.RECORDER, "observer", give_up_after_s=5)
    heard: set[tuple[str, str]] = set()
    lock = threading.Lock()

    def on_health(h: Health) -> None:
        with lock:
            heard.add((h.service, h.instance))

    def seen() -> set[tuple[str, str]]:
        with lock:
            return set(heard)

    try:
        observer.subscribe_health(on_health)
        assert wait_until(lambda: {("drone-agent", "agent-1"), ("commander", "commander-1")} <= seen(), 5.0), seen()
        # The commander's user putting a Health on the drone agent's key: dropped at the router.
        forged = agent.health().model_copy(update={"instance": "ghost", "drone": "sky1"})
        commander.session.put(keys.health("sky1", Service.DRONE_AGENT, "ghost"), encode(forged))
        time.sleep(0.5)
        assert ("drone-agent", "ghost") not in seen()
        assert ("vision-worker", "impostor") not in seen()
    finally:
        for bus in (agent, commander, impostor, observer):
            bus.close()


def test_roles_are_checked_when_the_settings_are_read():
    with pytest.raises(ValidationError, match="unknown role"):
        BusSettings(roles={"someone": ["pilot"]})
    with pytest.raises(AccessError, match="the roles are drone-agent, commander"):
        access_control({"someone": ["pilot"]})
    rules = access_control(ROLES)
    assert rules["default_permission"] == "deny"
    commander_policy = next(p for p in rules["policies"] if p["subjects"] == ["user-commander"])
    assert "commander-publishes" in commander_policy["rules"]
    assert "drone-agent-publishes" not in commander_policy["rules"]


def make_certificates(folder, *names: str, ca_name: str = "ca") -> None:
    """A CA and, signed by it, one certificate per name for localhost, as the docs' openssl commands make them."""
    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=30)

    curve = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    openssl("req", "-x509", *curve, "-keyout", f"{ca_name}.key", "-out", f"{ca_name}.pem", "-days", "2",
            "-subj", f"/CN={ca_name}")
    (folder / "localhost.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in names:
        openssl("req", *curve, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca_name}.pem", "-CAkey", f"{ca_name}.key",
                "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "localhost.ext")


def tls(folder, name: str, ca_name: str = "ca") -> TlsSettings:
    return TlsSettings(root_ca=str(folder / f"{ca_name}.pem"), certificate=str(folder / f"{name}.pem"),
                       private_key=str(folder / f"{name}.key"))


@pytest.mark.skipif(shutil.which("openssl") is None, reason="making test certificates needs the openssl command")
def test_over_mutual_tls_hosts_with_the_cas_certificates_talk_and_a_host_with_another_cas_cannot_connect(tmp_path):
    make_certificates(tmp_path, "router", "companion", "edge")
    make_certificates(tmp_path, "outsider", ca_name="other-ca")
    endpoint = f"tls/localhost:{free_port()}"
    stop = threading.Event()
    router = threading.Thread(target=run_router, args=([endpoint], stop),
                              kwargs={"like": BusSettings(tls=tls(tmp_path, "router"))}, daemon=True)
    router.start()
    time.sleep(0.5)
    agent = Bus(BusSettings(connect=[endpoint], tls=tls(tmp_path, "companion")), "sky1", Service.DRONE_AGENT,
                "agent-1", give_up_after_s=5)
    commander = Bus(BusSettings(connect=[endpoint], tls=tls(tmp_path, "edge")), "sky1", Service.COMMANDER,
                    "commander-1", give_up_after_s=5)
    got: list[Command] = []
    try:
        agent.subscribe(Topic.COMMAND, Command, got.append)
        time.sleep(0.3)
        commander.publisher(Topic.COMMAND, QoS.COMMAND).put(command("over-tls"))
        assert wait_until(lambda: len(got) == 1, 3.0) and got[0].name == "over-tls"
        with pytest.raises((StoppedWhileConnecting, BusError)):
            Bus(BusSettings(connect=[endpoint], tls=tls(tmp_path, "outsider", ca_name="other-ca")), "sky1",
                Service.COMMANDER, "commander-2", give_up_after_s=2)
    finally:
        agent.close()
        commander.close()
        stop.set()
        router.join(5)
    with pytest.raises(BusError, match="not found"):
        Bus(BusSettings(connect=[endpoint], tls=tls(tmp_path, "nobody")), "sky1", Service.COMMANDER, "c3",
            give_up_after_s=1)

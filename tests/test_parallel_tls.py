"""A cluster beyond one machine over Dask's TLS: a local TLS cluster (scheduler and worker bound to
127.0.0.1, certificates of a CA made here) gives the serial bench's rows through ``--scheduler
tls://… --security FILE``; a client whose certificate another CA signed is refused; a plain TCP
scheduler beyond loopback is warned about."""

from __future__ import annotations

import datetime
import importlib.util
import ipaddress
import logging

import pytest

from fgfusion import bench
from fgfusion.parallel import Engine, bench_parallel, is_loopback_address, load_security

HAVE_DASK = importlib.util.find_spec("distributed") is not None
HAVE_CRYPTOGRAPHY = importlib.util.find_spec("cryptography") is not None
HAVE_PSUTIL = importlib.util.find_spec("psutil") is not None  # a dependency of distributed
if HAVE_PSUTIL:
    import psutil
TIMING = {"runtime_s", "samples_per_s", "setup_s"}
SPECS = ["sim:thesis:seed=1,duration_s=20"]
METHODS = [("madgwick", {}), ("mahony", {"k_p": 0.5})]


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _write_pki(folder, ca_name="fgfusion test CA"):
    """A CA and, signed by it, one certificate and key per role (scheduler, worker, client), as
    PEM files in ``folder``; returns {role: (cert, key)} and the CA file."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)

    def name(cn):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write_key(key, path):
        path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name(ca_name)).issuer_name(name(ca_name))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    (folder / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    out = {}
    for role in ("scheduler", "worker", "client"):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(f"fgfusion {role}")).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
                .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                            x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        (folder / f"{role}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        write_key(key, folder / f"{role}-key.pem")
        out[role] = (folder / f"{role}.pem", folder / f"{role}-key.pem")
    return out, folder / "ca.pem"


def _security_file(path, certs_dir):
    # Dask's configuration format; paths relative to the file's folder
    rel = certs_dir.relative_to(path.parent)
    path.write_text("distributed:\n  comm:\n    require-encryption: true\n    tls:\n"
                    f"      ca-file: {rel}/ca.pem\n"
                    f"      client:\n        cert: {rel}/client.pem\n        key: {rel}/client-key.pem\n")
    return path


@pytest.mark.skipif(not (HAVE_DASK and HAVE_CRYPTOGRAPHY),
                    reason="dask.distributed and cryptography (the dev extra)")
def test_tls_cluster_rows_equal_serial_and_a_stranger_is_refused(tmp_path):
    import dask
    from distributed import LocalCluster, Security

    pki, ca = _write_pki(tmp_path / "pki")
    server = Security(require_encryption=True, tls_ca_file=str(ca),
                      tls_scheduler_cert=str(pki["scheduler"][0]), tls_scheduler_key=str(pki["scheduler"][1]),
                      tls_worker_cert=str(pki["worker"][0]), tls_worker_key=str(pki["worker"][1]),
                      tls_client_cert=str(pki["client"][0]), tls_client_key=str(pki["client"][1]))
    sec_file = _security_file(tmp_path / "security.yaml", tmp_path / "pki")
    serial = bench.run_bench(bench.load_sequences(SPECS), METHODS, progress=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tls://", host="127.0.0.1",
                      security=server, dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tls://127.0.0.1:")
        assert all(w.startswith("tls://127.0.0.1:") for w in cluster.scheduler_info["workers"])
        if HAVE_PSUTIL:  # and nothing of it (scheduler, worker, their HTTP servers) beyond loopback
            listening = [c.laddr.ip for c in psutil.Process().net_connections(kind="inet") if c.status == "LISTEN"]
            assert listening and all(ipaddress.ip_address(ip).is_loopback for ip in listening), listening
        res = bench_parallel(SPECS, METHODS, scheduler=address, security=str(sec_file), progress=False)
        assert res.meta["tls"] is True
        assert _strip(res.rows) == _strip(serial.rows)
        # a client with a certificate of another CA: the scheduler does not accept it
        _write_pki(tmp_path / "other", ca_name="someone else's CA")
        stranger = _security_file(tmp_path / "stranger.yaml", tmp_path / "other")
        with dask.config.set({"distributed.comm.timeouts.connect": "3s"}):
            with pytest.raises(OSError):
                with Engine(scheduler=address, security=str(stranger)):
                    pass
        # no certificates at all (and none in the Dask configuration): a clear error, no attempt
        with dask.config.set({"distributed.comm.tls.ca-file": None}):
            with pytest.raises(ValueError, match="--security"):
                with Engine(scheduler=address):
                    pass


@pytest.mark.skipif(not HAVE_DASK, reason="dask.distributed not installed (the parallel extra)")
def test_load_security_reads_dask_config_and_names_what_is_missing(tmp_path):
    for name in ("ca.pem", "c.pem", "k.pem"):
        (tmp_path / name).write_text("-")
    ok = tmp_path / "ok.json"  # JSON is YAML too
    ok.write_text('{"distributed": {"comm": {"tls": {"ca-file": "ca.pem", "client": {"cert": "c.pem", "key": "k.pem"}}}}}')
    sec = load_security(ok)
    assert sec.require_encryption and sec.tls_ca_file == str(tmp_path / "ca.pem")
    assert (sec.tls_client_cert, sec.tls_client_key) == (str(tmp_path / "c.pem"), str(tmp_path / "k.pem"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("distributed:\n  comm:\n    tls:\n      ca-file: ca.pem\n      client: {cert: nowhere.pem}\n")
    with pytest.raises(ValueError, match=r"client\.cert: .*nowhere\.pem not found"):
        load_security(bad)
    bad.write_text("distributed:\n  comm:\n    tls:\n      client: {cert: c.pem}\n")
    with pytest.raises(ValueError, match="ca-file missing"):
        load_security(bad)
    bad.write_text("tls: {ca-file: ca.pem}\n")
    with pytest.raises(ValueError, match="distributed.comm.tls"):
        load_security(bad)


def test_plain_scheduler_beyond_loopback_warns_and_tls_rules(caplog, tmp_path):
    # constructing the engine connects to nothing: the checks and the warning come first
    with caplog.at_level(logging.WARNING, logger="fgfusion.parallel"):
        for quiet in ("tcp://127.0.0.1:8786", "localhost:8786", "tcp://[::1]:8786", "tls://192.0.2.7:8786"):
            Engine(scheduler=quiet)
        assert not caplog.records
        Engine(scheduler="tcp://192.0.2.7:8786")  # TEST-NET-1: never a loopback address
    assert len(caplog.records) == 1 and "192.0.2.7" in caplog.text and "tls://" in caplog.text
    assert is_loopback_address("127.0.0.2:1") and not is_loopback_address("10.1.2.3:8786")
    with pytest.raises(ValueError, match="tls://"):
        Engine(scheduler="tcp://127.0.0.1:8786", security=str(tmp_path / "s.yaml"))
    with pytest.raises(ValueError, match="only with a scheduler"):
        Engine(workers=2, security=str(tmp_path / "s.yaml"))

"""A self-signed TLS certificate for trying ``robobert serve --tls-cert/--tls-key`` on one machine (the
tests and benchmarks use it too).

    from robobert.serve.testing import self_signed_certificate
    cert, key = self_signed_certificate(tmp_path)          # cert.pem and key.pem for 127.0.0.1
    PolicyClient("wss://127.0.0.1:PORT", ca_file=str(cert))  # the client trusts it by name
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path


def self_signed_certificate(folder: str | Path, host: str = "127.0.0.1", days: int = 1) -> tuple[Path, Path]:
    """Write ``folder/cert.pem`` and ``folder/key.pem``: an RSA-2048 certificate for the IP address ``host``
    valid ``days`` days, made with the ``openssl`` command. Returns (cert, key)."""
    if shutil.which("openssl") is None:
        raise RuntimeError("the openssl command is not installed: it makes the self-signed certificate")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", str(days), "-subj", f"/CN={host}", "-addext", f"subjectAltName=IP:{host}"],
                   check=True, capture_output=True, timeout=60)
    return cert, key

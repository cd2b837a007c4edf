"""The one health probe of an HTTP service (tracking, ``auxrl ui``, the local cluster): why a URL does not
answer 200 right now, in a few words."""


def http_problem(url: str, timeout: float = 2.0) -> str | None:
    """Why ``url`` does not answer 200 right now, in a few words (one try, no retries), or None."""
    import socket
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return None if response.status == 200 else f"HTTP {response.status}"
    except urllib.error.HTTPError as err:
        return f"HTTP {err.code}"
    except (urllib.error.URLError, OSError) as err:
        reason = getattr(err, "reason", err)
        if isinstance(reason, ConnectionRefusedError):
            return "connection refused (nothing listens there)"
        if isinstance(reason, socket.gaierror):
            return "unknown host"
        if isinstance(reason, TimeoutError | socket.timeout):
            return f"no answer within {timeout:g} s"
        return str(reason)[:80]


def http_ok(url: str, timeout: float = 2.0) -> bool:
    """Whether ``url`` answers 200 right now (one try, no retries): a service's health probe."""
    return http_problem(url, timeout) is None

"""reach: learned Hamilton-Jacobi reachability with MPC guidance (Feng, Qiu and Bansal)."""

__version__ = "0.1.0"


def load_value_function(path, device="cpu"):
    """Open a ground-truth file or a trained checkpoint as a value function: ``value(t, x)``,
    ``gradient(t, x)`` and ``safe_control(t, x)`` on batched tensors."""
    from reachcli.run.load import load_value_function as _load

    return _load(path, device=device)


def __getattr__(name: str):
    """``reachcli.SafetyFilter`` without importing torch for ``import reachcli`` (the CLI starts fast)."""
    if name == "SafetyFilter":
        from reachcli.method.safety_filter import SafetyFilter

        return SafetyFilter
    raise AttributeError(f"module 'reachcli' has no attribute {name!r}")


__all__ = ["SafetyFilter", "__version__", "load_value_function"]

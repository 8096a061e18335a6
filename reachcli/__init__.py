"""reach: learned Hamilton-Jacobi reachability with MPC guidance (Feng, Qiu and Bansal)."""

__version__ = "0.1.0"


def load_value_function(path, device="cpu"):
    """Open a ground-truth file or a trained checkpoint as a value function: ``value(t, x)``,
    ``gradient(t, x)`` and ``safe_control(t, x)`` on batched tensors."""
    from reachcli.load import load_value_function as _load

    return _load(path, device=device)


__all__ = ["__version__", "load_value_function"]

"""The `main()` every node shares, and the executor whose shutdown waits for running callbacks."""
from __future__ import annotations

import sys
import time

import rclpy
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

from .parameters import shared_parameter_names


def run_node(node_factory, doc: str, args: list[str] | None = None, executor=None) -> int:
    """The whole `main()` of a node: --help, init, construct (ValueError → clear error, exit 2),
    warn about each given parameter the node does not declare, spin until Ctrl-C or shutdown,
    clean up."""
    argv = list(sys.argv if args is None else args)
    if "-h" in argv or "--help" in argv:
        print(doc.strip())
        print("\nParameters are set with --ros-args -p name:=value or --params-file FILE; all of them, with\n"
              "defaults and ranges: `dynshield params` (docs/parameters.md).")
        return 0
    try:
        rclpy.init(args=argv)
    except Exception as exc:  # noqa: BLE001 — e.g. a parameters file rcl cannot parse ([0.1, 0]: mixed types)
        print(f"error: the ROS arguments or parameters file could not be read: {exc}", file=sys.stderr)
        return 2
    node = None
    try:
        node = node_factory()
    except (ValueError, ParameterException, NameValidationException, FileExistsError) as exc:
        # a bad parameter (a topic name rclpy refuses too) or an occupied run folder
        print(f"error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    warn = getattr(node, "warn_undeclared_overrides", None)
    if callable(warn):  # a mistyped name would otherwise be ignored without a word
        warn(shared_parameter_names(argv))
    try:
        if executor is None:
            rclpy.spin(node)
        else:
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        close = getattr(node, "close", None)
        if callable(close):
            close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


class DrainingExecutor(MultiThreadedExecutor):
    """A MultiThreadedExecutor whose shutdown() first lets the callbacks already handed to its
    threads finish. rclpy's (Jazzy) marks itself shut down before it checks whether to wait, so it
    never waits, and destroys its guard condition while a callback still running is about to
    trigger it: 'The following exception was never retrieved: cannot use Destroyable because
    destruction was requested'."""

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        """Wait up to `timeout_sec` (None: 10 s) for the running callbacks, then shut down; True when
        all had finished."""
        end = time.monotonic() + (10.0 if timeout_sec is None else timeout_sec)
        while any(not f.done() for f in self._futures) and time.monotonic() < end:
            time.sleep(0.005)
        drained = all(f.done() for f in self._futures)
        super().shutdown(timeout_sec=0)
        self._executor.shutdown(wait=drained)  # the thread pool: nothing is left to run
        return drained

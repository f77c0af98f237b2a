"""Service callbacks that cannot end the node. An exception escaping a callback ends rclpy's spin, and
with it the serving loop: here each service callback answers a refusal with the exception's reason
instead (`success` false, `message` or the parameter results' `reason` set), and it is logged."""

from __future__ import annotations

import functools

from rcl_interfaces.msg import SetParametersResult

from dmgdp_runtime.dds import WARN_EVERY_S


def refusal(request, response, reason: str):
    """`response` filled as a refusal, whatever the service type offers for one."""
    if hasattr(response, "success"):
        response.success = False
    if hasattr(response, "message"):
        response.message = reason
    if hasattr(response, "results") and hasattr(request, "parameters"):  # SetParameters
        response.results = [SetParametersResult(successful=False, reason=reason) for _ in request.parameters]
    if hasattr(response, "result") and isinstance(getattr(response, "result"), SetParametersResult):
        response.result = SetParametersResult(successful=False, reason=reason)  # SetParametersAtomically
    return response


def guard_services(node) -> None:
    """Wrap every service callback of `node` not wrapped yet (call again after creating services)."""
    for service in node.services:
        if getattr(service, "guarded", False):
            continue
        service.callback = _guarded(node, service.srv_name, service.callback)
        service.guarded = True


def _guarded(node, name: str, callback):
    def refuse(request, response, exc: Exception):
        reason = f"refused: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'no message'}"
        node.get_logger().error(f"{name}: {reason}", throttle_duration_sec=WARN_EVERY_S)
        return refusal(request, response, reason)

    @functools.wraps(callback)
    def guarded(request, response):
        try:
            return callback(request, response)
        except Exception as exc:  # a callback's own failure is this request's refusal
            return refuse(request, response, exc)
    return guarded

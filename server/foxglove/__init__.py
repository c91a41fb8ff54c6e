"""Foxglove: one set of channels (``channels``, ``scene``) that the MCAP export (``export``) and
the live WebSocket bridge (``live``, behind the access policy in ``guard``) both write."""

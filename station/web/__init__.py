"""The bench display: a local web page beside the scanner (live state, latest change, 3D view, history).

Public API::

    from station.web.server import start_web_server
    handle = start_web_server(config, history, daemon.bus, daemon.handle, triggers=daemon.triggers)
    handle.url      # http://127.0.0.1:8470/
    handle.stop()

``station web --config F`` runs it as its own process next to ``station run``.
"""

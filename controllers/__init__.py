"""Built-in control sources (installed as ``facerig_controllers``), registered as entry points.

Each turns its own wire messages into :class:`facerig.control.ControlEvent` values through the
:class:`facerig.control.source.Controller` base; none knows another's sockets, the region models or GL.
Heavy imports (pyzmq) stay inside methods so plugin discovery can import these modules cheaply.
"""

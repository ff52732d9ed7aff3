"""facerig: a headless animation server for a hybrid photoreal face (Paier, Hilsmann & Eisert 2020).

The flow is one direction: controllers -> control state -> region models -> compositor -> renderer
-> sinks.  Each stage lives in its own module with a small typed interface; the runtime owns the clock.
"""

__version__ = "0.1.0"

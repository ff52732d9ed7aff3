"""Wire formats, one module per stream, shared by servers, controllers and the tap/send tools."""

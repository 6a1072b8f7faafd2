"""HTTP and WebSocket routes, one module per resource; each only parses, calls and shapes."""

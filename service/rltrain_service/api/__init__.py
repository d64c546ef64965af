"""The HTTP and WebSocket API. It validates, queues and reads; it never trains."""

"""Jobs: the state machine, spec validation, the store the API uses and the queue workers use."""

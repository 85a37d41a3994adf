"""The simulator: scenarios, fault injection and sensor models around the thesis model."""

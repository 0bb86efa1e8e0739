"""The stage: a web page showing the creature live (three.js), fed over WebSocket."""

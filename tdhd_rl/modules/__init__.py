"""Policy modules (prefix encoder, action expert, flow-matching sampler)."""

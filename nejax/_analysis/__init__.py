"""Analysis without simulation: certificates, exact losses, linear responses, worst cases."""

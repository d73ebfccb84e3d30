"""The simulated human demonstrator: synthetic, seeded demonstrations and the hand that plays them."""

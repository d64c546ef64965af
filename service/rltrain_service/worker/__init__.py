"""Workers: separate OS processes that take jobs from the database queue and train them."""

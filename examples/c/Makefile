# Builds against an installed cranio through pkg-config:
#   PKG_CONFIG_PATH=<prefix>/lib/pkgconfig make
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra -std=c99
cranio_c_example: main.c
	$(CC) $(CFLAGS) -o $@ main.c $$(pkg-config --cflags --libs cranio libpng)
clean:
	rm -f cranio_c_example
.PHONY: clean

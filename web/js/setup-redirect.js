// The server prints the first-run link as /setup?token=...; the console is one page with hash routes.
location.replace('/#/setup' + location.search);

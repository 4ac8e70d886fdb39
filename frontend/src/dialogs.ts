// The two questions the page asks: the operator's name (first visit; changeable from the top bar)
// and the server's token (off loopback, once per tab, again when the server refuses it). Both are
// non-modal <dialog>s: the e-stop button stays clickable while one is open.
import { nameProblem } from "./operator";

function byId<T extends HTMLElement>(id: string): T {
  const found = document.getElementById(id);
  if (!found) throw new Error(`#${id} is missing from the page`);
  return found as T;
}

let namePending: Promise<string | null> | null = null;

/**
 * Asks the operator's name. `required`: no way out but a name (first visit); else Cancel keeps
 * the current one (null).
 */
export function askName(current: string | null, required: boolean): Promise<string | null> {
  namePending ??= new Promise<string | null>((resolve) => {
    const dialog = byId<HTMLDialogElement>("name-dialog");
    const form = byId<HTMLFormElement>("name-form");
    const input = byId<HTMLInputElement>("name-input");
    const error = byId("name-error");
    const cancel = byId<HTMLButtonElement>("name-cancel");
    input.value = current ?? "";
    error.hidden = true;
    cancel.hidden = required;
    const done = (name: string | null) => {
      form.removeEventListener("submit", submit);
      cancel.removeEventListener("click", dismiss);
      dialog.close();
      namePending = null;
      resolve(name);
    };
    const submit = (e: Event) => {
      e.preventDefault();
      const problem = nameProblem(input.value);
      if (problem) {
        error.textContent = problem;
        error.hidden = false;
        input.focus();
        return;
      }
      done(input.value.trim());
    };
    const dismiss = () => done(null);
    form.addEventListener("submit", submit);
    cancel.addEventListener("click", dismiss);
    dialog.show();
    input.focus();
    input.select();
  });
  return namePending;
}

/**
 * Asks for the server's token until `accept` takes one (it checks it with the server); `message`
 * says why it is asked.
 */
export function askToken(message: string, accept: (token: string) => Promise<boolean>): Promise<string> {
  return new Promise<string>((resolve) => {
    const dialog = byId<HTMLDialogElement>("token-dialog");
    const form = byId<HTMLFormElement>("token-form");
    const input = byId<HTMLInputElement>("token-input");
    const why = byId("token-why");
    const error = byId("token-error");
    const submitButton = byId<HTMLButtonElement>("token-submit");
    why.textContent = message;
    input.value = "";
    error.hidden = true;
    const submit = async (e: Event) => {
      e.preventDefault();
      const token = input.value.trim();
      if (!token) {
        error.textContent = "Paste the token the server printed when it started.";
        error.hidden = false;
        return;
      }
      submitButton.disabled = true;
      const ok = await accept(token).finally(() => (submitButton.disabled = false));
      if (!ok) {
        error.textContent = "The server refused this token. Check it and try again.";
        error.hidden = false;
        input.select();
        return;
      }
      form.removeEventListener("submit", submit);
      dialog.close();
      resolve(token);
    };
    form.addEventListener("submit", submit);
    dialog.show();
    input.focus();
  });
}

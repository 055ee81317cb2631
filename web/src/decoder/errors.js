/**
 * Errors of the meshwave decoder.
 * @module
 */

/** A `.mwv` stream is malformed, truncated, unsupported or corrupted (docs/format.md). */
export class FormatError extends Error {
  /**
   * @param {string} message what is wrong
   * @param {string} chunk the chunk it was found in ("file header", "HEADER", "LF", "DETAIL 2", ...)
   * @param {number} offset byte offset in the stream (or in the payload, as the message says)
   */
  constructor(message, chunk, offset) {
    super(`${message} (chunk ${chunk}, byte offset ${offset})`);
    this.name = 'FormatError';
    /** @type {string} */
    this.chunk = chunk;
    /** @type {number} */
    this.offset = offset;
  }
}
